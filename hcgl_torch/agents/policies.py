"""Policies batched over runs: parameters ``[R, ...]``, observations ``[R, E, obs_dim]``.

Linear policies hold weights ``[R, action_dim, n_features]`` (zero init, no bias) and act with
them (:meth:`LinearPolicy.act`). A black-box agent instead binds a per-element parameter
vector ``theta [R, E, n_params]`` at each call: :meth:`LinearPolicy.act_with` (``theta`` is the
row-major flattening of an ``[action_dim, n_features]`` weight matrix, as the original's
``get_weights``), so the policy's own weights are not used by black-box agents.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from hcgl_torch.agents.distributions import init_tensor, per_run
from hcgl_torch.agents.features import FeatureMap, Tiles, as_features, linear_on_features
from hcgl_torch.rng import RunRNG

ArrayLike = Tensor | Sequence[float] | float


class ParametricPolicy(nn.Module):
    """What a black-box agent needs of a policy: ``action_dim``, ``n_params`` and
    :meth:`act_with` (actions from a per-element parameter vector)."""

    action_dim: int
    #: size of the parameter vector ``theta`` a black-box agent binds
    n_params: int

    def build(self, runs: int, dtype: torch.dtype = torch.float32) -> None:
        """(Re)allocate per-run parameters (called by the agent); none by default."""

    def act_with(self, theta: Tensor, obs: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Actions ``[R, E, A]`` with per-element parameters ``theta [R, E or 1, n_params]``."""
        raise NotImplementedError


class FunctionPolicy(ParametricPolicy):
    """A policy given by a function ``fn(theta [R, E, n], obs [R, E, obs_dim]) -> [R, E, A]``
    (e.g. the flat Segway policy ``|w1| wrap(alpha - w0 x) + |w2| alpha_dot + |w3| beta_dot``).

    :param fn: the vectorised action function.
    :param n_params: size of theta.
    :param action_dim: action size.
    """

    def __init__(self, fn: Callable[[Tensor, Tensor], Tensor], n_params: int, action_dim: int = 1) -> None:
        super().__init__()
        self.fn = fn
        self.n_params = int(n_params)
        self.action_dim = int(action_dim)

    def act_with(self, theta: Tensor, obs: Tensor) -> Tensor:
        return self.fn(theta, obs)


class LinearPolicy(ParametricPolicy):
    """Base of policies linear in their weights ``W [R, action_dim, n_features]``.

    :param features: feature map, or an ``int`` input size (identity features).
    :param action_dim: action size.
    :param weights_init: initial ``W`` (``[A, F]``, ``[R, A, F]`` or flat); default zeros.
    """

    def __init__(
        self, features: FeatureMap | int, action_dim: int = 1, weights_init: ArrayLike | None = None
    ) -> None:
        super().__init__()
        self.features = as_features(features)
        self.action_dim = int(action_dim)
        self.n_features = self.features.n_features
        self._weights_init = None if weights_init is None else init_tensor(weights_init)
        self.build(1)

    @property
    def n_params(self) -> int:
        """Size of the parameter vector ``theta`` a black-box agent binds (``A * F``)."""
        return self.action_dim * self.n_features

    def build(self, runs: int, dtype: torch.dtype = torch.float32) -> None:
        """(Re)allocate the per-run parameters from the init values (called by the agent)."""
        shape = (self.action_dim, self.n_features)
        if self._weights_init is None:
            w = torch.zeros(runs, *shape, dtype=dtype)
        else:
            w = per_run(self._weights_init.to(dtype), runs, shape, "weights_init")
        self.weights = nn.Parameter(w, requires_grad=False)
        self.runs = int(runs)

    def _theta_weights(self, theta: Tensor) -> Tensor:
        if theta.shape[-1] != self.n_params:
            raise ValueError(
                f"{type(self).__name__}: theta has {theta.shape[-1]} params, need {self.n_params}"
            )
        return theta.reshape(*theta.shape[:-1], self.action_dim, self.n_features)

    def act(self, obs: Tensor) -> Tensor:
        """Actions ``[R, E, A]`` with the policy's own weights."""
        return self.act_with(self.weights.reshape(self.runs, 1, -1), obs)

    def get_flat(self) -> Tensor:
        """The learned parameters as one vector per run ``[R, n]``."""
        return self.weights.detach().reshape(self.runs, -1).clone()

    def set_flat(self, flat: Tensor) -> None:
        """Set the parameters from ``flat [R, n]``."""
        self.weights.data.copy_(flat.reshape(self.weights.shape))


class DeterministicPolicy(LinearPolicy):
    """``a = W phi(s)`` (linear, no bias).

    :param features: feature map, or an ``int`` input size (identity features).
    :param action_dim: action size.
    :param weights_init: initial ``W``; default zeros.
    """

    def act_with(self, theta: Tensor, obs: Tensor) -> Tensor:
        return self.features.linear(self._theta_weights(theta), obs)


class DeterministicControlPolicy(LinearPolicy):
    """``a = |W| phi(s)``: positive gains (the original's "forced stable" low level).

    Not differentiable in a useful way, so meant for black-box agents.

    :param features: feature map, or an ``int`` input size (identity: ``a = |w| . x``).
    :param action_dim: action size.
    :param weights_init: initial ``W``; default zeros.
    """

    def act_with(self, theta: Tensor, obs: Tensor) -> Tensor:
        return self.features.linear(self._theta_weights(theta).abs(), obs)


class DiagonalGaussianPolicy(LinearPolicy):
    """``a ~ N(W phi(s), diag(std^2))`` with ``std`` a raw learned parameter (may cross zero).

    The parameter vector (for :meth:`get_flat`, :meth:`grad_log_prob`) is ``[W.flatten(), std]``.

    :param features: feature map, or an ``int`` input size.
    :param mean_init: initial mean ``[A]`` on a single constant feature (``PolynomialBasis()``):
        sets ``W[:, 0]``; needs ``n_features == 1`` (use ``weights_init`` otherwise).
    :param std_init: initial std, scalar or ``[A]`` (or ``[R, A]``).
    :param action_dim: action size (default: inferred from ``mean_init`` / ``std_init``, else 1).
    :param weights_init: initial ``W`` ``[A, F]``; default zeros.
    """

    def __init__(
        self,
        features: FeatureMap | int,
        mean_init: ArrayLike | None = None,
        std_init: ArrayLike = 1.0,
        action_dim: int | None = None,
        weights_init: ArrayLike | None = None,
    ) -> None:
        self._std_init = init_tensor(std_init)
        m = None if mean_init is None else init_tensor(mean_init)
        if action_dim is None:  # from the mean's or the std's size
            given = self._std_init if m is None else m
            action_dim = given.shape[-1] if given.dim() else 1
        feats = as_features(features)
        if m is not None:
            if weights_init is not None:
                raise ValueError("DiagonalGaussianPolicy: give mean_init or weights_init, not both")
            if feats.n_features != 1:
                raise ValueError("DiagonalGaussianPolicy: mean_init needs a single (constant) feature")
            weights_init = m.reshape(int(action_dim), 1) if m.dim() <= 1 else m.unsqueeze(-1)
        super().__init__(feats, int(action_dim), weights_init)

    @property
    def n_params(self) -> int:
        return self.action_dim * self.n_features + self.action_dim

    def build(self, runs: int, dtype: torch.dtype = torch.float32) -> None:
        super().build(runs, dtype)
        std = per_run(self._std_init.to(dtype), runs, (self.action_dim,), "std_init")
        self.std = nn.Parameter(std, requires_grad=False)

    def mean(self, obs: Tensor, weights: Tensor | None = None, runs: Tensor | None = None) -> Tensor:
        """Mean action ``[R, E, A]`` (with ``weights`` instead of the policy's own, if given;
        ``runs``: ``obs`` are rows of the batch, :meth:`~hcgl_torch.agents.features.FeatureMap.linear`)."""
        return self.features.linear(self.weights if weights is None else weights, obs, runs)

    def act(self, obs: Tensor) -> Tensor:
        return self.mean(obs)

    def sample(self, obs: Tensor, rng: RunRNG, deterministic: bool = False, active: Tensor | None = None,
               weights: Tensor | None = None, std: Tensor | None = None) -> Tensor:
        """``a = mean + std * z`` with ``z`` from ``rng`` (runs in ``active`` draw, default all);
        the mean if deterministic. ``weights`` / ``std``: use these instead of the policy's own
        (the masked engine keeps the parameters in its state)."""
        mu = self.mean(obs, weights)
        if deterministic:
            return mu
        z = rng.normal(tuple(mu.shape), active, dtype=mu.dtype).to(mu.device)
        return mu + (self.std if std is None else std).unsqueeze(1) * z

    def grad_log_prob(self, obs: Tensor, action: Tensor, runs: Tensor | None = None,
                      weights: Tensor | None = None, std: Tensor | None = None) -> Tensor:
        """Closed-form ``d log pi / d [W, std]`` ``[R, E, A*F + A]``.

        ``dW_kf = (a_k - mu_k) / std_k^2 * phi_f``; ``dstd_k = (a_k - mu_k)^2 / std_k^3 - 1/std_k``.
        With ``runs [n]`` (int64), ``obs [n, E', obs_dim]`` and ``action [n, E', A]`` are rows
        of the batch and row i uses the parameters of run ``runs[i]``. ``weights`` / ``std``:
        use these instead of the policy's own.
        """
        w = self.weights if weights is None else weights
        std = self.std if std is None else std
        if runs is not None:
            w, std = w.index_select(0, runs), std.index_select(0, runs)
        std = std.unsqueeze(1)
        phi = self.features(obs)
        delta = action - linear_on_features(w, phi)
        g_w = (delta / std**2).unsqueeze(-1) * phi.unsqueeze(-2)
        g_std = delta**2 / std**3 - 1.0 / std
        return torch.cat([g_w.flatten(-2), g_std], dim=-1)

    @property
    def sparse_scores(self) -> bool:
        """On :class:`~hcgl_torch.agents.features.Tiles` (and this class's :meth:`grad_log_prob`):
        :meth:`score_entries` gives the scores by their entries that can be non-zero."""
        return type(self.features) is Tiles and type(self).grad_log_prob is DiagonalGaussianPolicy.grad_log_prob

    def score_entries(self, obs: Tensor, action: Tensor, runs: Tensor, weights: Tensor, std: Tensor
                      ) -> tuple[Tensor, Tensor]:
        """:meth:`grad_log_prob` on tiles (:attr:`sparse_scores`) by its entries that can be
        non-zero (a tile per tiling, the std): their columns ``[n, T A + A]`` and values, for
        rows ``obs [n, 1, D]``, ``action [n, 1, A]`` of the runs ``runs [n]``. The mean is the
        dense ``(w * phi).sum(-1)``: the bits of that sum depend on where its non-zero terms
        are, so it is summed over the same ``F`` places."""
        A, F, n = self.action_dim, self.n_features, obs.shape[0]
        std = std.index_select(0, runs).unsqueeze(1)  # [n, 1, A]
        cols, inside = self.features.columns(obs.reshape(n, -1), A)  # [n, A, T]
        w = weights.reshape(weights.shape[0], A * F)[runs.reshape(-1, 1, 1), cols]
        phi = inside.to(obs.dtype).unsqueeze(1)  # [n, 1, T]: phi at the tiles
        picked = (w * phi).reshape(n, -1)
        cols = cols.reshape(n, -1)
        mu = torch.zeros(n, A * F, dtype=picked.dtype).scatter_(1, cols, picked).view(n, 1, A, F).sum(-1)
        delta = action - mu
        g_w = (delta / std**2).unsqueeze(-1) * phi.unsqueeze(1)  # [n, 1, A, T]
        g_std = delta**2 / std**3 - 1.0 / std
        cols = torch.cat([cols, (A * F + torch.arange(A)).expand(n, A)], 1)
        return cols, torch.cat([g_w.reshape(n, -1), g_std.reshape(n, A)], 1)

    def get_flat(self) -> Tensor:
        return torch.cat([self.weights.detach().reshape(self.runs, -1), self.std.detach()], dim=-1)

    def set_flat(self, flat: Tensor) -> None:
        n_w = self.action_dim * self.n_features
        super().set_flat(flat[:, :n_w])
        self.std.data.copy_(flat[:, n_w:])


class LearnsGaussianPolicy:
    """A mix-in of the agents that learn ``[W, std]`` of a :class:`DiagonalGaussianPolicy`
    ``self.policy`` (GPOMDP, REINFORCE, eNAC): their parameters, built per run in the agent's dtype."""

    def _rebuild(self, dtype: torch.dtype) -> None:
        self.policy.build(self.runs, dtype)

    def param_keys(self) -> dict[str, nn.Parameter]:
        return {"W": self.policy.weights, "std": self.policy.std}

    def parameter_norm(self) -> Tensor:
        return self.policy.get_flat().norm(dim=-1)


class EpsilonGreedy:
    """Epsilon-greedy over action values, greedy ties broken uniformly at random.

    :param epsilon: exploration probability, a float or a per-run tensor ``[R]``; settable.
    """

    def __init__(self, epsilon: float | Tensor = 0.1) -> None:
        self.epsilon = epsilon

    def sample(self, q: Tensor, rng: RunRNG, epsilon: float | Tensor | None = None,
               active: Tensor | None = None) -> Tensor:
        """Actions ``[R, E]`` (int64) for values ``q [R, E, A]``; runs in ``active`` draw
        (default all)."""
        eps = self.epsilon if epsilon is None else epsilon
        runs, envs, n_actions = q.shape
        explore = rng.uniform((runs, envs), active, dtype=torch.float64).to(q.device)
        random_action = rng.integers(n_actions, (runs, envs), active).to(q.device)
        tie = rng.uniform((runs, envs, n_actions), active, dtype=torch.float64).to(q.device)
        is_max = q == q.max(-1, keepdim=True).values
        greedy = torch.where(is_max, tie, torch.full_like(tie, -1.0)).argmax(-1)
        eps_t = torch.as_tensor(eps, dtype=torch.float64, device=q.device)
        if eps_t.dim() == 1:
            eps_t = eps_t.unsqueeze(1)
        return torch.where(explore < eps_t, random_action, greedy)
