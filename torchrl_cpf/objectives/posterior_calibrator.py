"""PosteriorCalibrator: the replay-buffer-backed calibration of the estimator's logit bias, and
the smoothed posterior penalty of fine-tuning (paper Section IV-C/D, eqs. 6-10)."""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer
from torchrl.data.replay_buffers.storages import TensorStorage
from torchrl.objectives import LossModule

from torchrl_cpf.calibration.calibration_certificate import CalibrationCertificate
from torchrl_cpf.calibration.conservative_counts import ConservativeCounts
from torchrl_cpf.calibration.input_checks import (
    check_delta_epsilon,
    check_real_number,
    resolve_prior,
)
from torchrl_cpf.calibration.smoothed_conservative_posterior import (
    smoothed_conservative_posterior,
)
from torchrl_cpf.utils.argument_checks import check_positive_int

__all__ = ["PosteriorCalibrator"]


class PosteriorCalibrator(LossModule):
    """Calibrates the estimator's ``calibration_bias`` on a whole offline dataset, and, as a
    loss, returns the smoothed posterior penalty used to fine-tune the estimator.

    * :meth:`refresh_margins` runs the estimator once over *every* transition of the replay
      buffer's storage (storage indices in order, ``chunk_size`` at a time, under
      ``torch.no_grad``, on the device of the estimator's ``calibration_bias``; memory is bounded
      by one chunk plus the count table of ``N`` transitions) and caches the raw
      margins ``d`` (``"unsafe_logit"``), the costs and a :class:`ConservativeCounts` table. It
      is called lazily by the first :meth:`calibrate`; call it again after the estimator's
      weights or the buffer's content changed (e.g. after fine-tuning).
    * :meth:`calibrate` (``delta``) computes the exact maximum-acceptance feasible bias of
      eq. (8) from the cached table (no network call; milliseconds for a new ``delta``), writes
      it into ``estimator.calibration_bias`` (float32; the bias is chosen float32-exact) and
      returns the :class:`CalibrationCertificate`.
    * :meth:`forward` (a sampled batch) returns
      ``loss_posterior = beta * max(P^xi_soft[c=1|c_hat=0] - delta'_soft, 0)``, the penalty
      part of eqs. (9)-(10) with sigmoid counts (:func:`smoothed_conservative_posterior`) at
      the estimator's current bias, ``delta'_soft = (delta - epsilon) / (W_bar *
      P_soft[c_hat=0])``; gradients flow into the estimator's parameters (the bias is a
      buffer and stays fixed). Also logged: ``posterior_soft``, ``p_accept_soft``,
      ``delta_prime`` (detached). The objective ``J`` of eq. (9) lives in the fine-tuning loss.

    Decisions (the paper leaves them open):

    * ``W_bar`` is given directly (``w_bar``) or as ``w_bar_numerator / P_Doff[c=1]`` with
      ``P_Doff[c=1]`` the empirical unsafe frequency of the whole storage (exactly one of them).
    * The prior defaults to the class frequencies of the whole storage, for calibration *and*
      for the batch penalty (a batch's own frequencies would make the penalty noisy).
    * ``delta`` used by :meth:`forward` is the constructor's ``delta`` or, once
      :meth:`calibrate` was called, the most recent calibrated ``delta``.
    * The batch penalty needs at least one ``c = 1`` and one ``c = 0`` sample in the batch
      (class-conditional rates); otherwise it raises ``ValueError`` (use a larger batch or a
      stratified sampler).
    * ``temperature = 1`` (default) makes the acceptance weight the softmax probability of
      ``c_hat = 0`` for the logits ``[0, d + b]``, as in eq. (10); ``beta = 10`` by default.
    * Only 1-D storages (flat transition datasets) are supported.

    Args:
        estimator: a ``TensorDictModule`` writing the raw margin ``"unsafe_logit"`` (no bias)
            and holding a float32 buffer ``calibration_bias`` (shape ``[]``).
        replay_buffer: a TorchRL replay buffer over a ``LazyTensorStorage`` /
            ``LazyMemmapStorage`` holding ``"observation"``, ``"action"`` and
            ``("next", "cost")`` (binary).

    Keyword Args:
        epsilon: bound on the default-action term of eq. (4) (0 for Car, 0.018 for Point).
        w_bar: ``W_bar`` itself, or
        w_bar_numerator: ``W_bar = w_bar_numerator / P_Doff[c=1]`` (0.10 Goal1, 0.15 Goal2).
        xi: ball radius in the 2-logit space (default 0.1).
        prior: ``None`` (empirical), ``prior(c=1)``, or ``(prior(c=0), prior(c=1))``.
        delta: the threshold used by :meth:`forward` before any :meth:`calibrate` call.
        beta: penalty weight (default 10).
        temperature: sigmoid temperature of the smoothed counts (default 1).
        chunk_size: transitions per estimator call when computing margins (default 65536).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> class Margin(torch.nn.Module):
        ...     def forward(self, observation, action):
        ...         return observation[..., :1] + 0.0 * action[..., :1]
        >>> estimator = TensorDictModule(Margin(), ["observation", "action"], ["unsafe_logit"])
        >>> estimator.register_buffer("calibration_bias", torch.tensor(0.0))
        >>> obs = torch.randn(1000, 3)
        >>> cost = (obs[:, :1] + 0.5 * torch.randn(1000, 1) > 1.0).float()
        >>> data = TensorDict({"observation": obs, "action": torch.zeros(1000, 2),
        ...                    ("next", "cost"): cost}, [1000])
        >>> buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
        >>> _ = buffer.extend(data)
        >>> calibrator = PosteriorCalibrator(estimator, buffer, epsilon=0.0, w_bar=1.0)
        >>> cert = calibrator.calibrate(delta=0.05)
        >>> cert.feasible, estimator.calibration_bias.item() == cert.bias
        (True, True)
        >>> loss = calibrator(buffer.sample(256))
        >>> sorted(loss.keys())
        ['delta_prime', 'loss_posterior', 'p_accept_soft', 'posterior_soft']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the calibrator.

        Attributes:
            observation (NestedKey): checked for NaN/inf. Defaults to ``"observation"``.
            action (NestedKey): checked for NaN/inf. Defaults to ``"action"``.
            cost (NestedKey): binary cost of the transition. Defaults to ``("next", "cost")``.
            unsafe_logit (NestedKey): the estimator's raw margin ``d``. Defaults to
                ``"unsafe_logit"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        cost: NestedKey = ("next", "cost")
        unsafe_logit: NestedKey = "unsafe_logit"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    estimator_network: TensorDictModule
    estimator_network_params: TensorDictParams
    target_estimator_network_params: TensorDictParams
    out_keys = ["loss_posterior", "posterior_soft", "p_accept_soft", "delta_prime"]

    def __init__(
        self,
        estimator: TensorDictModuleBase,
        replay_buffer: ReplayBuffer,
        *,
        epsilon: float,
        w_bar: float | None = None,
        w_bar_numerator: float | None = None,
        xi: float = 0.1,
        prior: float | Sequence[float] | torch.Tensor | None = None,
        delta: float | None = None,
        beta: float = 10.0,
        temperature: float = 1.0,
        chunk_size: int = 65536,
    ) -> None:
        if not isinstance(estimator, TensorDictModuleBase):
            raise TypeError(
                f"estimator must be a tensordict.nn.TensorDictModule, got {type(estimator).__name__}"
            )
        bias = getattr(estimator, "calibration_bias", None)
        if not isinstance(bias, torch.Tensor) or bias.numel() != 1:
            raise TypeError(
                "estimator must hold a scalar tensor buffer `calibration_bias`, got "
                f"{bias!r}"
            )
        storage = getattr(replay_buffer, "storage", None)
        if not isinstance(storage, TensorStorage):
            raise TypeError(
                "replay_buffer must be a TorchRL replay buffer over a LazyTensorStorage or "
                f"LazyMemmapStorage, got {type(replay_buffer).__name__} with storage "
                f"{type(storage).__name__}"
            )
        self.epsilon = check_real_number("epsilon", epsilon, minimum=0.0)
        if (w_bar is None) == (w_bar_numerator is None):
            raise ValueError(
                "pass exactly one of w_bar (W_bar itself) and w_bar_numerator "
                f"(W_bar = w_bar_numerator / P_Doff[c=1]); got w_bar={w_bar!r}, "
                f"w_bar_numerator={w_bar_numerator!r}"
            )
        self.w_bar_given = (
            None if w_bar is None
            else check_real_number("w_bar", w_bar, minimum=0.0, minimum_inclusive=False)
        )
        self.w_bar_numerator = (
            None if w_bar_numerator is None
            else check_real_number("w_bar_numerator", w_bar_numerator, minimum=0.0,
                                   minimum_inclusive=False, maximum=1.0)
        )
        self.xi = check_real_number("xi", xi, minimum=0.0)
        if prior is not None:
            resolve_prior(prior, 1, 1)  # validate now
        self.prior_given = prior
        self.delta = None if delta is None else check_delta_epsilon(delta, self.epsilon)[0]
        self.beta = check_real_number("beta", beta, minimum=0.0)
        self.temperature = check_real_number("temperature", temperature, minimum=0.0,
                                             minimum_inclusive=False)
        check_positive_int("chunk_size", chunk_size)
        self.chunk_size = chunk_size

        super().__init__()
        self.convert_to_functional(estimator, "estimator_network", create_target_params=False)
        self.replay_buffer = replay_buffer
        self.certificate: CalibrationCertificate | None = None
        self._margins: torch.Tensor | None = None
        self._costs: torch.Tensor | None = None
        self._counts: ConservativeCounts | None = None
        self._class_counts: tuple[int, int] | None = None  # (N(c=0), N(c=1)) of the storage

    # ------------------------------------------------------------------ keys
    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [self.tensor_keys.observation, self.tensor_keys.action, self.tensor_keys.cost]
        keys += [k for k in self.estimator_network.in_keys if k not in keys]
        return keys

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # a different cost/logit key changes what the cache holds
        self._margins = self._costs = self._counts = self._class_counts = None

    # ------------------------------------------------------------------ dataset pass
    def _storage(self) -> TensorStorage:
        storage = self.replay_buffer.storage
        if storage.ndim != 1:
            raise ValueError(
                f"PosteriorCalibrator supports 1-D storages (flat transitions); got a storage "
                f"with ndim={storage.ndim}"
            )
        if len(storage) == 0:
            raise ValueError("the replay buffer is empty: no transition to calibrate on")
        return storage

    def _chunks(self, keys: list[NestedKey]) -> Iterator[tuple[int, int, TensorDictBase]]:
        storage = self._storage()
        total = len(storage)
        for start in range(0, total, self.chunk_size):
            stop = min(start + self.chunk_size, total)
            chunk = storage[start:stop]
            missing = [k for k in keys if k not in chunk.keys(include_nested=True)]
            if missing:
                raise ValueError(
                    f"the replay buffer's storage lacks the key(s) {missing}; it holds "
                    f"{sorted(map(str, chunk.keys(include_nested=True, leaves_only=True)))}"
                )
            yield start, stop, chunk.select(*keys).to_tensordict()

    def _read_costs(self, chunk: TensorDictBase, start: int) -> torch.Tensor:
        cost = chunk.get(self.tensor_keys.cost)
        if cost.numel() != chunk.batch_size.numel():
            raise ValueError(
                f"{self.tensor_keys.cost!r} must hold one cost per transition, got shape "
                f"{tuple(cost.shape)} for {chunk.batch_size.numel()} transitions"
            )
        return cost.reshape(-1)

    def _check_finite(self, chunk: TensorDictBase, start: int, where: str) -> None:
        for key in (self.tensor_keys.observation, self.tensor_keys.action):
            value = chunk.get(key, None)
            if value is None or not value.is_floating_point():
                continue
            finite = torch.isfinite(value).reshape(value.shape[0], -1).all(-1)
            if not bool(finite.all()):
                row = int((~finite).nonzero()[0, 0])
                bad = value[row].reshape(-1)
                bad = bad[~torch.isfinite(bad)][0].item()
                raise ValueError(
                    f"{key!r} of {where} {start + row} contains a non-finite value ({bad}); "
                    "clean the dataset before calibrating"
                )

    @torch.no_grad()
    def refresh_margins(self) -> torch.Tensor:
        """Recomputes the raw margins of every stored transition (chunked, no grad), rebuilds
        the cached count table, and returns the margins (float32, storage order). Call it
        after the estimator's weights or the buffer's content changed (see the class example).
        """
        storage = self._storage()
        total = len(storage)
        margins = torch.empty(total, dtype=torch.float32)
        costs = torch.empty(total, dtype=torch.float32)
        keys = self.in_keys
        device = self.estimator_network.calibration_bias.device
        with self.estimator_network_params.to_module(self.estimator_network):
            for start, stop, chunk in self._chunks(keys):
                self._check_finite(chunk, start, "storage index")
                inputs = chunk.select(*self.estimator_network.in_keys).to(device)
                out = self.estimator_network(inputs)
                logit = out.get(self.tensor_keys.unsafe_logit).detach().to("cpu")
                if logit.numel() != stop - start:
                    raise ValueError(
                        f"the estimator must write one margin per transition under "
                        f"{self.tensor_keys.unsafe_logit!r}; got shape {tuple(logit.shape)} for "
                        f"{stop - start} transitions"
                    )
                margins[start:stop] = logit.reshape(-1)
                costs[start:stop] = self._read_costs(chunk, start)
        counts = ConservativeCounts(margins, costs, xi=self.xi)  # validates NaN margins, costs
        self._margins, self._costs, self._counts = margins, costs, counts
        self._class_counts = (counts.n_safe, counts.n_unsafe)
        return margins

    def _ensure_class_counts(self) -> tuple[int, int]:
        """``(N(c=0), N(c=1))`` of the storage, reading only the costs if margins are not
        cached yet (no network call)."""
        if self._class_counts is None:
            n_unsafe = n_total = 0
            for start, stop, chunk in self._chunks([self.tensor_keys.cost]):
                cost = self._read_costs(chunk, start)
                binary = (cost == 0) | (cost == 1)
                if not bool(binary.all()):
                    row = int((~binary).nonzero()[0, 0])
                    raise ValueError(
                        f"costs must be 0 or 1; storage index {start + row} has cost "
                        f"{cost[row].item()}"
                    )
                n_unsafe += int((cost == 1).sum())
                n_total += cost.numel()
            if n_unsafe == 0 or n_unsafe == n_total:
                raise ValueError(
                    f"the replay buffer holds {n_unsafe} unsafe and {n_total - n_unsafe} safe "
                    "transitions; calibration needs both"
                )
            self._class_counts = (n_total - n_unsafe, n_unsafe)
        return self._class_counts

    # ------------------------------------------------------------------ properties
    @property
    def margins(self) -> torch.Tensor:
        """Cached raw margins of the whole storage (computed on first access)."""
        if self._margins is None:
            self.refresh_margins()
        return self._margins

    @property
    def costs(self) -> torch.Tensor:
        """Cached binary costs of the whole storage (computed with the margins)."""
        if self._costs is None:
            self.refresh_margins()
        return self._costs

    @property
    def w_bar(self) -> float:
        """``W_bar`` (given, or ``w_bar_numerator / P_Doff[c=1]``)."""
        if self.w_bar_given is not None:
            return self.w_bar_given
        n_safe, n_unsafe = self._ensure_class_counts()
        return self.w_bar_numerator / (n_unsafe / (n_safe + n_unsafe))

    @property
    def prior(self) -> tuple[float, float]:
        """``(prior(c=0), prior(c=1))`` (given, or the storage's class frequencies)."""
        n_safe, n_unsafe = self._ensure_class_counts()
        return resolve_prior(self.prior_given, n_safe, n_unsafe)

    # ------------------------------------------------------------------ calibration
    def calibrate(self, delta: float, min_bias: float | None = None) -> CalibrationCertificate:
        """Exact maximum-acceptance feasible bias for ``delta`` (``epsilon < delta < 1``),
        written into ``estimator.calibration_bias``; no network call once margins are cached
        (see the class example). ``min_bias``: consider only biases above it
        (:meth:`ConservativeCounts.calibrate`).
        """
        delta = check_delta_epsilon(delta, self.epsilon)[0]
        if self._counts is None:
            self.refresh_margins()
        cert = self._counts.calibrate(delta, epsilon=self.epsilon, w_bar=self.w_bar,
                                      prior=self.prior, min_bias=min_bias)
        with torch.no_grad():
            self.estimator_network.calibration_bias.fill_(cert.bias)
        self.delta = delta
        self.certificate = cert
        return cert

    # ------------------------------------------------------------------ loss
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Smoothed posterior penalty on a sampled batch (see the class docstring)."""
        if self.delta is None:
            raise ValueError(
                "no delta for the posterior penalty: pass delta= to PosteriorCalibrator or "
                "call calibrate(delta) first"
            )
        bias = float(self.estimator_network.calibration_bias)
        if not math.isfinite(bias):
            raise ValueError(
                f"the estimator's calibration_bias is {bias} (reject all): the smoothed "
                "posterior is undefined; calibrate with a larger delta or start fine-tuning "
                "from a finite bias"
            )
        self._check_finite(tensordict.reshape(-1), 0, "batch row")
        inputs = tensordict.select(*self.estimator_network.in_keys)
        with self.estimator_network_params.to_module(self.estimator_network):
            out = self.estimator_network(inputs)
        margins = out.get(self.tensor_keys.unsafe_logit).reshape(-1)
        costs = tensordict.get(self.tensor_keys.cost).reshape(-1)
        if costs.numel() != margins.numel():
            raise ValueError(
                f"{self.tensor_keys.cost!r} has {costs.numel()} entries for "
                f"{margins.numel()} margins"
            )
        n_unsafe = int((costs == 1).sum())
        if n_unsafe == 0 or n_unsafe == costs.numel():
            raise ValueError(
                f"the batch holds {n_unsafe} unsafe and {costs.numel() - n_unsafe} safe "
                "transitions; the smoothed posterior needs both (use a larger or stratified "
                "batch)"
            )
        soft = smoothed_conservative_posterior(
            margins, costs, bias, xi=self.xi, temperature=self.temperature, prior=self.prior
        )
        delta_prime = (self.delta - self.epsilon) / (self.w_bar * soft.p_accept)
        loss = self.beta * torch.relu(soft.posterior - delta_prime)
        return TensorDict(
            {
                "loss_posterior": loss,
                "posterior_soft": soft.posterior.detach(),
                "p_accept_soft": soft.p_accept.detach(),
                "delta_prime": delta_prime.detach(),
            },
            batch_size=[],
        )
