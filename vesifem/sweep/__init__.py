"""Families of runs: sweep files (:mod:`.spec`), bisection (:mod:`.bisect`), the cases and
shared shapes on the workers (:mod:`.cases`), the Dask driver (:mod:`.driver`) and the fits
and figures of ``vesifem analyze`` (:mod:`.analysis`)."""

from vesifem.sweep.spec import SweepError, SweepSpec

__all__ = ["SweepError", "SweepSpec"]
