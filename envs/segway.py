"""SegwayLinearMotion (the paper's Segway), natively batched (reference section 2.2).

State ``[x, alpha, alpha_dot, beta_dot]`` (position, pendulum angle, pendulum rate, wheel
rate); action ``u`` = torque clipped to ``+-5``. The dynamics are integrated over
``dt = 0.01`` with ``u`` held constant by classical RK4 with :data:`SUBSTEPS` = 4 substeps,
then alpha is wrapped to ``(-pi, pi]``. The original used an adaptive solver; measured in
float64 against a converged solution, one step errs by < 1e-6 relative (|err| / (1 + |s|))
on the states visited under the paper's initial policy distribution, including falls with
|beta_dot| ~ 250 (3 substeps: 1.7e-6, 2: 8.5e-6), and by ~3e-7 from the initial state.

Reward timing: as in the original, the reward is computed on the *post-step* state s':
``-10000`` (absorbing) if ``|alpha'| > pi/2`` or ``|x'| > 2``, else ``-s'^T diag(10, 3, 0.1, 0.1) s'``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import SimpleNamespace

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Composite, Unbounded

from envs.base import BatchedEnv, scalar_consts
from envs.ship_steering import wrap_angle
from hcgl_torch.compiling import maybe_compile
from hcgl_torch.rng import RunRNG

MR, MP, IP, IR = 0.6, 2.55, 2.6e-2, 9.08e-4
L, R_WHEEL, G = 0.138, 0.055, 9.81
DT = 0.01
MAX_U = 5.0
GOAL_DISTANCE = 1.0
FALL_REWARD = -10000.0
SUBSTEPS = 4
Q_DIAG = (10.0, 3.0, 0.1, 0.1)
INITIAL_STATE = (-1.0, -math.pi / 8, 0.0, 0.0)

_H1 = (MR + MP) * R_WHEEL**2 + IR
_H3 = L**2 * MP + IP
_H2C = MP * R_WHEEL * L  # h2 = _H2C cos(alpha)
_LMR = L * MP * R_WHEEL
_GLM = G * L * MP


def segway_consts(dtype: torch.dtype, device: torch.device | str | None = None) -> SimpleNamespace:
    """0-d constant tensors of the Segway step (see :func:`~envs.base.scalar_consts`)."""
    return scalar_consts(
        dtype, device, neg_h1h3_s=-_H1 * _H3 / _H2C, pi=math.pi, inv_two_pi=0.5 / math.pi,
        half_pi=0.5 * math.pi, x_max=2.0 * GOAL_DISTANCE, zero=0.0, fall_reward=FALL_REWARD,
    )  # fmt: skip


def segway_accelerations(
    alpha: Tensor, wp: Tensor, neg_u: Tensor, u: Tensor, c: SimpleNamespace
) -> tuple[Tensor, Tensor]:
    """Pendulum and wheel accelerations ``(omega_P_dot, beta_dot_dot)`` (pure function).

    Parameters
    ----------
    alpha, wp:
        pendulum angle and rate ``omega_P`` (any common shape).
    neg_u, u:
        minus the torque and the torque (clipped), same shape.
    c:
        constants from :func:`segway_consts`.

    With ``A = l Mp r sin(alpha) omega_P^2`` and ``B = g l Mp sin(alpha)`` the reference reads
    ``omega_P_dot = (h1 (B - u) - h2 (A + u)) / D`` and ``beta_dot_dot = (h3 (A + u) - h2 (B - u)) / D``.
    """
    # all terms divided by Mp r l (h2 = Mp r l cos(alpha)), which saves the h2 product
    sa, ca = torch.sin(alpha), torch.cos(alpha)
    neg_d = torch.addcmul(c.neg_h1h3_s, ca, ca, value=_H2C)  # (h2^2 - h1 h3) / (Mp r l)
    b_minus_u = torch.add(neg_u, sa, alpha=_GLM)
    a_plus_u = torch.addcmul(u, sa, wp * wp, value=_LMR)
    wp_dot = torch.sub(ca * a_plus_u, b_minus_u, alpha=_H1 / _H2C) / neg_d
    bdd = torch.sub(ca * b_minus_u, a_plus_u, alpha=_H3 / _H2C) / neg_d
    return wp_dot, bdd


def segway_integrate(
    x: Tensor,
    alpha: Tensor,
    wp: Tensor,
    bd: Tensor,
    u: Tensor,
    dt: float = DT,
    substeps: int = SUBSTEPS,
    c: SimpleNamespace | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Classical RK4 over ``dt`` with ``substeps`` equal substeps, ``u`` held constant.

    Parameters
    ----------
    x, alpha, wp, bd:
        state components (any common shape): position, pendulum angle, pendulum rate,
        wheel rate.
    u:
        clipped torques, same shape.
    dt:
        integration interval.
    substeps:
        number of RK4 substeps.
    c:
        constants from :func:`segway_consts` (built from ``u``'s dtype when None).

    Returns the components at ``t + dt`` (alpha not wrapped). ``x`` enters no derivative
    (``x_dot = -r beta_dot``), so it is only accumulated.
    """
    c = segway_consts(u.dtype, u.device) if c is None else c
    h = dt / substeps
    hh, h6 = 0.5 * h, h / 6.0
    neg_u = -u
    for _ in range(substeps):
        # the accelerations depend on (alpha, omega_P) only: the stages need no x, beta_dot
        a1, b1 = segway_accelerations(alpha, wp, neg_u, u, c)
        wp2 = torch.add(wp, a1, alpha=hh)
        a2, b2 = segway_accelerations(torch.add(alpha, wp, alpha=hh), wp2, neg_u, u, c)
        wp3 = torch.add(wp, a2, alpha=hh)
        a3, b3 = segway_accelerations(torch.add(alpha, wp2, alpha=hh), wp3, neg_u, u, c)
        a4, b4 = segway_accelerations(torch.add(alpha, wp3, alpha=h), torch.add(wp, a3, alpha=h), neg_u, u, c)
        # wp + 2 wp2 + 2 wp3 + wp4 = 6 wp + h (a1 + a2 + a3) (likewise for beta_dot), so
        # alpha' = alpha + h wp + h h/6 (a1 + a2 + a3) and x' = x - r (h bd + h h/6 (b1 + b2 + b3))
        a23, b23 = a2 + a3, b2 + b3
        sa, sb = a1 + a23, b1 + b23
        x = torch.add(torch.add(x, bd, alpha=-R_WHEEL * h), sb, alpha=-R_WHEEL * h * h6)
        alpha = torch.add(torch.add(alpha, wp, alpha=h), sa, alpha=h * h6)
        wp = torch.add(wp, torch.add(sa, a23) + a4, alpha=h6)
        bd = torch.add(bd, torch.add(sb, b23) + b4, alpha=h6)
    return x, alpha, wp, bd


def segway_transition(
    state: Tensor, alive0: Tensor, u: Tensor, c: SimpleNamespace, substeps: int = SUBSTEPS
) -> tuple[Tensor, Tensor, Tensor]:
    """One ``dt`` of every element (pure; the env's step, compiled or not).

    Parameters: ``state [4, *S]``, ``alive0`` (bool, S: alive before the step; the others
    keep their state and get reward 0), ``u`` clipped torques (S), ``c`` from
    :func:`segway_consts`. Returns ``(state', alive', reward)``; see the module docstring.
    """
    x0, al0, wp0, bd0 = state.unbind(0)
    x, al, wp, bd = segway_integrate(x0, al0, wp0, bd0, u, DT, substeps, c)
    x = torch.where(alive0, x, x0)
    al = torch.where(alive0, wrap_angle(al, c.pi, c.inv_two_pi), al0)
    wp = torch.where(alive0, wp, wp0)
    bd = torch.where(alive0, bd, bd0)
    fall = (al.abs() > c.half_pi) | (x.abs() > c.x_max)
    q = Q_DIAG  # reward on the post-step state: -s'^T diag(q) s'
    neg_cost = torch.addcmul(c.zero, x, x, value=-q[0])
    for comp, qi in ((al, q[1]), (wp, q[2]), (bd, q[3])):
        neg_cost = torch.addcmul(neg_cost, comp, comp, value=-qi)
    reward = torch.where(alive0, torch.where(fall, c.fall_reward, neg_cost), c.zero)
    return torch.stack([x, al, wp, bd]), alive0 & ~fall, reward


class SegwayLinearMotion(BatchedEnv):
    """The linear-motion Segway task, batched.

    Parameters
    ----------
    batch_size:
        any batch shape; the leading dim is the run dim for >= 2 dims (see :mod:`envs.base`).
    device, dtype, seed, contiguous_obs, compile_step:
        see :class:`~envs.base.BatchedEnv` (the dynamics run in ``dtype``).
    substeps:
        RK4 substeps per ``dt`` (default :data:`SUBSTEPS`).
    first_angle_from_action:
        the original's flat-Segway bug as an opt-in reference quirk (reference section 4.6):
        its policy wrote ``wrap(alpha - w0 x)`` into the state array that ``reset()`` had
        returned, which was the env's own, so the first step integrated from that angle
        instead of the initial one. With True the action is ``[u, alpha0]`` (``[*batch, 2]``) and
        the first step of every episode (step counter 0) integrates from ``alpha0`` in place of
        the state's angle; later steps ignore ``alpha0``. Default False: ``[u]``.

    Keys: ``"observation"`` ``[*batch, 4]``, ``"action"`` ``[*batch, 1]`` (torque), ``"reward"``,
    ``"done"``, ``"terminated"``, ``"truncated"`` ``[*batch, 1]``. Horizon 1500, gamma 0.99.
    Initial state ``[-1, -pi/8, 0, 0]`` (deterministic).
    """

    gamma = 0.99
    horizon = 1500
    obs_dim = 4
    max_u = MAX_U
    goal_distance = GOAL_DISTANCE

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int = 0,
        substeps: int = SUBSTEPS,
        contiguous_obs: bool = False,
        compile_step: bool = False,
        first_angle_from_action: bool = False,
    ) -> None:
        super().__init__(batch_size, device, dtype, seed, salt=0x5E6A, contiguous_obs=contiguous_obs,
                         compile_step=compile_step)
        self.substeps = int(substeps)
        self.first_angle_from_action = bool(first_angle_from_action)
        self._transition = maybe_compile(segway_transition, self.compile_step)
        dev, b = self._tensor_device, self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*b, 4), dtype=dtype, device=dev), shape=b, device=dev
        )
        if self.first_angle_from_action:
            low = torch.tensor([-MAX_U, -math.pi], dtype=dtype, device=dev).expand(*b, 2)
            action = Bounded(low, -low, shape=(*b, 2), dtype=dtype, device=dev)
        else:
            action = Bounded(-MAX_U, MAX_U, shape=(*b, 1), dtype=dtype, device=dev)
        self.action_spec = Composite(action=action, shape=b, device=dev)
        self._init = torch.tensor(INITIAL_STATE, dtype=dtype, device=dev)
        self._c = segway_consts(dtype, dev)

    def _initial_state(self, mask: Tensor | None, rng: RunRNG | None = None) -> Tensor:
        return self._init.reshape(4, *([1] * len(self._elem_shape))).expand(4, *self._elem_shape)

    def _first_angle(self, buf: Tensor, t: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """With :attr:`first_angle_from_action`: the state with ``alpha0`` (``action[..., 1]``)
        as the angle where the step counter is 0, and the torque ``action[..., :1]``."""
        if not self.first_angle_from_action:
            return buf, action
        action = action.to(self.dtype)
        alpha = torch.where(t == 0, action[..., 1:2], buf[1])
        return torch.stack([buf[0], alpha, buf[2], buf[3]]), action[..., :1]

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One ``dt`` of every element; see the module docstring for the reward."""
        buf, u = self._first_angle(self._buf, self._t, tensordict.get("action"))
        u = u.to(self.dtype).clamp(-MAX_U, MAX_U)
        alive0 = self._alive
        buf, alive, reward = self._transition(buf, alive0, u, self._c, self.substeps)
        return self._commit(buf, alive, alive0, reward)

    def pure_step(self, es: dict[str, Tensor], action: Tensor) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        if self.first_angle_from_action:
            buf, action = self._first_angle(es["buf"], es["t"], action)
            es = {**es, "buf": buf}
        return super().pure_step(es, action)

    def _pure_transition(self, buf: Tensor, alive0: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return segway_transition(buf, alive0, action.to(self.dtype).clamp(-MAX_U, MAX_U), self._c, self.substeps)
