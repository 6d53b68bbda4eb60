"""The warning raised when calibration can only certify rejecting every action."""
from __future__ import annotations

__all__ = ["RejectAllWarning"]


class RejectAllWarning(UserWarning):
    """Calibration returned ``bias = +inf``: every candidate is predicted unsafe.

    The deployed filter then always falls back to the default action. It is feasible (the bound
    is ``epsilon <= delta``) but almost never what the user wants: raise ``delta``, lower ``xi``
    or ``W_bar``, or improve the estimator.

    Examples:
        >>> import warnings
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     warnings.warn("reject all", RejectAllWarning)
        >>> caught[0].category.__name__
        'RejectAllWarning'
    """
