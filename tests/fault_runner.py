"""Runs the vesifem command line with a fault injected: ``fault_runner.py EXC@K ARGS...``
raises the exception EXC when the run steps from step K (the integrator the run calls is
wrapped), then behaves as ``python -m vesifem.cli.main ARGS...``. Used by
tests/test_reliability.py for faults a small scene cannot provoke on its own."""

import sys

import numpy as np

import vesifem.dynamics.stepper as stepper
from vesifem.cli.main import main
from vesifem.dynamics.model import SolverError
from vesifem.linalg import KrylovError

EXCEPTIONS = {"FloatingPointError": FloatingPointError, "MemoryError": MemoryError,
              "LinAlgError": np.linalg.LinAlgError, "KrylovError": KrylovError,
              "SolverError": SolverError, "KeyboardInterrupt": KeyboardInterrupt}


def inject(name: str, at: int) -> None:
    real = stepper.integrate

    def integrate(model, state, *args, **kwargs):
        if state.step == at:
            raise EXCEPTIONS[name](f"injected {name} at step {at}")
        return real(model, state, *args, **kwargs)

    stepper.integrate = integrate


if __name__ == "__main__":
    exc, at = sys.argv[1].split("@")
    inject(exc, int(at))
    sys.exit(main(sys.argv[2:]))
