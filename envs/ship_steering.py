"""ShipSteering (small and big), natively batched (reference section 2.1).

State ``[x, y, theta, omega]``, action ``[r]`` (desired turning rate, clipped to
``+-omega_max``). One env step = 3 Euler substeps of ``dt = 0.2``; leaving the field clips the
position, gives -100 and is absorbing; crossing the gate segment gives 0 and is absorbing;
otherwise the step costs -1. Both events stop the remaining substeps (vectorised: an element
that terminated in a substep keeps its state through the later substeps).

Implementation notes: the gate test is the reference's, rewritten without divisions (same
decisions up to rounding at exact ties). theta is wrapped to ``(-pi, pi]`` once after the
last substep instead of after each one: cos/sin are 2 pi-periodic, so this only changes
rounding (~1 ulp) in the substeps following a wrap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import SimpleNamespace

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Composite

from envs.base import BatchedEnv, scalar_consts
from hcgl_torch.compiling import maybe_compile
from hcgl_torch.rng import RunRNG

V = 3.0
T = 5.0
DT = 0.2
SUBSTEPS = 3
OMEGA_MAX = math.pi / 12
OUT_REWARD = -100.0
SUCCESS_REWARD = 0.0
STEP_REWARD = -1.0
_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI


def wrap_angle(
    a: Tensor,
    pi: Tensor | float = math.pi,
    inv_two_pi: Tensor | float = _INV_TWO_PI,
    out: Tensor | None = None,
) -> Tensor:
    """Angle wrapped to ``(-pi, pi]``; exact (returns ``a`` itself) for ``a`` already in range.

    Parameters
    ----------
    a:
        angles.
    pi, inv_two_pi:
        optional 0-d tensors of pi and 1/(2 pi) in ``a``'s dtype (faster than floats).
    out:
        optional output tensor (may be ``a`` itself).
    """
    k = torch.ceil((a - pi) * inv_two_pi)
    return torch.add(a, k, alpha=-_TWO_PI, out=out)


def ship_consts(
    field: float,
    gate_start: tuple[float, float],
    gate_end: tuple[float, float],
    dtype: torch.dtype,
    device: torch.device | str | None = None,
) -> SimpleNamespace:
    """The constants of :func:`ship_substeps`: 0-d tensors (see :func:`~envs.base.scalar_consts`)
    for operands, plus ``field_f`` and ``rvy_f`` as floats (clamp bounds and ``alpha`` args)."""
    rvx, rvy = gate_end[0] - gate_start[0], gate_end[1] - gate_start[1]
    c = scalar_consts(
        dtype, device, pi=math.pi, inv_two_pi=_INV_TWO_PI, zero=0.0, kw=DT / T,
        sx=gate_start[0], sy=gate_start[1], rvx=rvx,
    )  # fmt: skip
    c.field_f, c.rvy_f = float(field), float(rvy)
    return c


def ship_substeps(
    x: Tensor,
    y: Tensor,
    theta: Tensor,
    omega: Tensor,
    r: Tensor,
    active: Tensor,
    c: SimpleNamespace,
    substeps: int = SUBSTEPS,
) -> tuple[Tensor, Tensor, Tensor]:
    """Integrates one env step of the ship for every element (pure, vectorised).

    Parameters
    ----------
    x, y, theta, omega:
        state components, one common shape S.
    r:
        clipped turning-rate command, shape S.
    active:
        bool, shape S: elements that move; inactive ones keep their state.
    c:
        constants from :func:`ship_consts` (field size, gate, ... in the state's dtype).
    substeps:
        number of Euler substeps of ``DT``.

    Returns
    -------
    ``(state, left, alive)``: the new state ``[4, *S]``; ``left`` (bool, S): the element left
    the field during this step; ``alive`` (bool, S): still active (not absorbed, not
    inactive on entry). Gate crossers are ``active & ~alive & ~left``.
    """
    vdt, keep, rvy, field = V * DT, 1.0 - DT / T, c.rvy_f, c.field_f
    kwr = r * c.kw
    out = torch.empty((4, *x.shape), dtype=x.dtype, device=x.device)  # the last substep writes here
    left = side0 = None
    for k in range(substeps):
        cos, sin = torch.cos(theta), torch.sin(theta)
        nx = torch.add(x, cos, alpha=vdt)
        ny = torch.add(y, sin, alpha=vdt)
        nth = torch.add(theta, omega, alpha=DT)  # wrapped once, after the last substep
        nom = torch.add(kwr, omega, alpha=keep)  # omega + (r - omega) dt / T
        cx, cy = nx.clamp(0.0, field), ny.clamp(0.0, field)
        oob = (cx != nx) | (cy != ny)
        # The reference's gate test in division-free form. With q = start - s, d the move and
        # den = cross(rv, d): u in [0, 1] iff cross(rv, q) and cross(rv, q + d) differ in sign
        # (or one is 0); t in [0, 1] iff cross(q, d) (cross(q, d) - den) <= 0; den == 0 is no
        # crossing. Both crosses with d are taken with d / vdt (same signs). cross(rv, q + d)
        # is the next substep's cross(rv, q) for the elements that go on.
        qx, qy = x - c.sx, y - c.sy
        if side0 is None:
            side0 = torch.sub(qy * c.rvx, qx, alpha=rvy)
        den = torch.sub(sin * c.rvx, cos, alpha=rvy)
        side1 = torch.add(side0, den, alpha=vdt)
        tn = qx * sin - qy * cos
        cross = (torch.maximum(side0 * side1, tn * (tn - den)) <= c.zero) & (den != c.zero)
        side0 = side1
        dst = out.unbind(0) if k == substeps - 1 else (None, None, None, None)
        x = torch.where(active, cx, x, out=dst[0])
        y = torch.where(active, cy, y, out=dst[1])
        theta = torch.where(active, nth, theta, out=dst[2])
        omega = torch.where(active, nom, omega, out=dst[3])
        hit = active & oob
        left = hit if left is None else left | hit
        active = active > (oob | cross)  # active & ~(oob | cross)
    wrap_angle(theta, c.pi, c.inv_two_pi, out=out[2])
    return out, left, active


def ship_transition(state: Tensor, alive0: Tensor, r: Tensor, c: SimpleNamespace) -> tuple[Tensor, Tensor, Tensor]:
    """One env step of every element (pure; the env's step, compiled or not): the new state
    ``[4, *S]``, the alive flags and the reward (-1 while alive, -100 on leaving the field,
    0 on the gate and once terminated)."""
    new, left, alive = ship_substeps(*state.unbind(0), r, alive0, c)
    reward = torch.where(left, c.out_reward, torch.where(alive, c.step_reward, c.zero))
    return new, alive, reward


def _heading_north(dtype: torch.dtype) -> float:
    """The ``dtype`` value nearest to pi/2 from below. float32's nearest value to pi/2 lies
    above it, so ``cos`` would be negative and a ship starting at ``x = 0`` heading north
    would leave the field at its first substep, unlike the float64 original."""
    t = torch.tensor(math.pi / 2, dtype=dtype)
    if float(t) > math.pi / 2:
        t = torch.nextafter(t, torch.zeros((), dtype=dtype))
    return float(t)


class ShipSteering(BatchedEnv):
    """The ship-steering task, small (F=150) or big (F=1000), batched.

    Parameters
    ----------
    small:
        True: F=150, gate (100,120)-(120,100), fixed start [0, 0, pi/2, 0] (pi/2 rounded
        down in ``dtype``, see :func:`_heading_north`).
        False: F=1000, gate (350,400)-(450,400), start uniform in
        ``[0,F]x[0,F]x[-pi,pi]x[-pi/12,pi/12]`` (drawn from the per-run RunRNG).
    batch_size:
        any batch shape; the leading dim is the run dim for >= 2 dims (see :mod:`envs.base`).
    device, dtype, seed, contiguous_obs, compile_step:
        see :class:`~envs.base.BatchedEnv`.

    Keys: ``"observation"`` ``[*batch, 4]``, ``"action"`` ``[*batch, 1]``, ``"reward"``,
    ``"done"``, ``"terminated"``, ``"truncated"`` ``[*batch, 1]``. Horizon 5000, gamma 0.99.
    """

    gamma = 0.99
    horizon = 5000
    obs_dim = 4
    omega_max = OMEGA_MAX

    def __init__(
        self,
        small: bool = True,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int = 0,
        contiguous_obs: bool = False,
        compile_step: bool = False,
    ) -> None:
        super().__init__(batch_size, device, dtype, seed, salt=0x5A1B, contiguous_obs=contiguous_obs,
                         compile_step=compile_step)
        self._transition = maybe_compile(ship_transition, self.compile_step)
        self.small = bool(small)
        if self.small:
            self.field_size = 150.0
            self.gate_start: tuple[float, float] = (100.0, 120.0)
            self.gate_end: tuple[float, float] = (120.0, 100.0)
        else:
            self.field_size = 1000.0
            self.gate_start = (350.0, 400.0)
            self.gate_end = (450.0, 400.0)
        dev, b, f = self._tensor_device, self.batch_size, self.field_size
        self._obs_low = torch.tensor([0.0, 0.0, -math.pi, -OMEGA_MAX], dtype=dtype, device=dev)
        self._obs_high = torch.tensor([f, f, math.pi, OMEGA_MAX], dtype=dtype, device=dev)
        self.observation_spec = Composite(
            observation=Bounded(
                self._obs_low.expand(*b, 4),
                self._obs_high.expand(*b, 4),
                shape=(*b, 4),
                dtype=dtype,
                device=dev,
            ),
            shape=b,
            device=dev,
        )
        self.action_spec = Composite(
            action=Bounded(-OMEGA_MAX, OMEGA_MAX, shape=(*b, 1), dtype=dtype, device=dev), shape=b, device=dev
        )
        self._init_small = torch.tensor([0.0, 0.0, _heading_north(dtype), 0.0], dtype=dtype, device=dev)
        self._c = ship_consts(self.field_size, self.gate_start, self.gate_end, dtype, dev)
        self._c.out_reward = torch.tensor(OUT_REWARD, dtype=dtype, device=dev)
        self._c.step_reward = torch.tensor(STEP_REWARD, dtype=dtype, device=dev)

    def _initial_state(self, mask: Tensor | None, rng: RunRNG | None = None) -> Tensor:
        ones = [1] * len(self._elem_shape)
        if self.small:
            return self._init_small.reshape(4, *ones).expand(4, *self._elem_shape)
        active = None if mask is None else self._per_run(mask)
        n = self.batch_size.numel() // self.runs
        u = (self.rng if rng is None else rng).uniform((self.runs, n, 4), active, torch.float64)
        u = u.to(self._tensor_device)
        u = u.reshape(*self._elem_shape, 4).movedim(-1, 0)
        low = self._obs_low.to(torch.float64).reshape(4, *ones)
        high = self._obs_high.to(torch.float64).reshape(4, *ones)
        return (low + (high - low) * u).to(self.dtype)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One env step of every element (3 substeps); see the module docstring."""
        r = tensordict.get("action").to(self.dtype).clamp(-OMEGA_MAX, OMEGA_MAX)
        alive0 = self._alive
        buf, alive, reward = self._transition(self._buf, alive0, r, self._c)
        return self._commit(buf, alive, alive0, reward)

    def _pure_transition(self, buf: Tensor, alive0: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return ship_transition(buf, alive0, action.to(self.dtype).clamp(-OMEGA_MAX, OMEGA_MAX), self._c)
