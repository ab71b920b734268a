"""How a calibration is fitted: one frozen record, checked once.

:class:`FitOptions` is what :func:`calibrate.fit.run_calibration`, the
cross-validation refits, the method comparison and the nightly job share,
instead of an argument list each passes on to the next.
"""

from __future__ import annotations

from dataclasses import dataclass

from calibrate.errors import InputError
from calibrate.params import METHODS, PARAM_NAMES, PARAM_SETS, free_mask
from calibrate.report import cost_unit

LOSSES = ("linear", "soft_l1", "huber")
WEIGHTINGS = ("joint", "none")
"""``joint``: whitened residuals from the joints' quantisation (default);
``none``: the paper's unweighted Eq. 3."""
PRIORS = ("tolerances", "none")
"""``tolerances``: Gaussian priors from the station's tolerances, maximum a
posteriori (default); ``none``: least squares on the data alone."""


@dataclass(frozen=True)
class FitOptions:
    """How to fit: method, free parameters, seed, loss, noise model and prior.

    Attributes
    ----------
    method : {"lm", "pso", "ga", "qpso", "sapso"}
    param_set : {"full", "paper12"} or tuple of str
        A named set, or the names of the parameters free to move (the
        others are fixed at nominal; the report's ``param_set`` is then
        the names joined by commas).
    seed : int
        Seeds the ``numpy.random.Generator`` of the swarms and of the folds.
    polish : bool
        Finish a swarm method with ``lm`` from its result.
    loss : {"linear", "soft_l1", "huber"}
        Robust loss, for ``lm`` only (the swarms minimise the plain sum of
        squares and say so).
    weighting : {"joint", "none"}
        ``joint`` (default) fits the residuals whitened by each pose's
        covariance from the joints' quantisation; ``none`` is the paper's
        unweighted Eq. 3 (mm^2).
    prior : {"tolerances", "none"}
        ``tolerances`` (default): the maximum a posteriori fit with Gaussian
        priors of the station's tolerances around nominal; ``none``: the
        data alone.  ``weighting="none", prior="none"`` reproduces the paper.
    holdout : bool
        Also compute the cross-validated ΣRMS (refits once per fold).
    encoder_terms : bool
        Let the fit carry the encoders' harmonic terms the poses hold
        (:mod:`calibrate.encoder_select`; default); False fits the 15
        parameters only.

    Raises
    ------
    InputError
        Unknown method, parameter set, loss, weighting or prior, or a prior
        without weighting (on construction).
    """

    method: str = "lm"
    param_set: str | tuple[str, ...] = "full"
    seed: int = 0
    polish: bool = False
    loss: str = "linear"
    weighting: str = "joint"
    prior: str = "tolerances"
    holdout: bool = True
    encoder_terms: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"unknown method {self.method!r} (choose one of {', '.join(METHODS)})")
        if isinstance(self.param_set, str):
            if self.param_set not in PARAM_SETS:
                raise InputError(f"unknown parameter set {self.param_set!r} "
                                 f"(choose one of {', '.join(PARAM_SETS)})")
        else:
            names = tuple(self.param_set)
            unknown = [n for n in names if n not in PARAM_NAMES]
            if unknown or not names:
                raise InputError(f"free parameters must be some of {', '.join(PARAM_NAMES)}; got {list(names)}")
            object.__setattr__(self, "param_set", names)
        if self.loss not in LOSSES:
            raise InputError(f"unknown loss {self.loss!r} (choose one of {', '.join(LOSSES)})")
        if self.weighting not in WEIGHTINGS:
            raise InputError(f"unknown weighting {self.weighting!r} (choose one of {', '.join(WEIGHTINGS)})")
        if self.prior not in PRIORS:
            raise InputError(f"unknown prior {self.prior!r} (choose one of {', '.join(PRIORS)})")
        if self.prior != "none" and self.weighting == "none":
            raise InputError("a prior needs the noise model to weigh the data against it: use weighting "
                             "'joint' with the prior, or prior 'none' for the paper's unweighted Eq. 3")

    @property
    def free(self):
        """(15,) bool: the parameters free to move."""
        return free_mask(self.param_set)

    @property
    def param_set_name(self) -> str:
        """The set's name, or the free parameters' names joined by commas."""
        if isinstance(self.param_set, str):
            return self.param_set
        return ",".join(n for n, f in zip(PARAM_NAMES, self.free) if f)

    @property
    def robust(self) -> bool:
        """A robust loss: outlying poses weigh little."""
        return self.loss != "linear"

    @property
    def cost_unit(self) -> str:
        """The unit of the fit's cost: ``mm^2`` for the paper's unweighted Eq. 3, else ``chi^2``."""
        return cost_unit(self.weighting, self.prior)
