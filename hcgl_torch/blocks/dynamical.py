"""Dynamical-system blocks: explicit per-element state, reset at episode start."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from hcgl_torch.blocks.base import Block, Cycle, GraphError
from hcgl_torch.keys import Frame, NestedKey, as_keys, expand_mask


def _zeros_like_input(frame: Frame, key: tuple[str, ...]) -> Tensor:
    value = frame.read(key)
    return torch.zeros_like(value, dtype=value.dtype if value.is_floating_point() else torch.float32)


class SampleHold(Block):
    """Latches its inputs when an alarm fired on the previous cycle, holds them otherwise.

    ========== ============================================================
    keys       meaning
    ========== ============================================================
    in_keys    values to latch (current cycle)
    out_keys   latched values, one per input
    alarm_keys latch where any fired on the previous cycle; always latches
               at episode start (so on reset it outputs the current values)
    ========== ============================================================
    """

    sync_free = True

    def __init__(
        self,
        name: str,
        in_keys: list[NestedKey] | NestedKey,
        out_keys: list[NestedKey] | NestedKey,
        alarm_keys: list[NestedKey] | NestedKey,
    ) -> None:
        super().__init__(name, in_keys, out_keys, alarm_keys)
        if len(self.inputs) != len(self.outputs):
            raise GraphError(f"block '{name}': SampleHold needs one out_key per in_key")
        if not self.alarm_keys:
            raise GraphError(f"block '{name}': SampleHold needs alarm_keys (when to latch)")

    def compute(self, frame: Frame, state: dict, cycle: Cycle) -> None:
        for src, dst in zip(self.inputs, self.outputs):
            frame.write(dst, frame.read(src))

    def describe(self) -> str:
        return "sample & hold"


class Integrator(Block):
    """Discrete integrator ``x_k = x_{k-1} + dt * u_k`` with output ``x_k``; ``x_{-1} = init``.

    ======== ===========================
    keys     meaning
    ======== ===========================
    in_key   u (current cycle)
    out_key  x
    ======== ===========================
    """

    has_state = True
    sync_free = True

    def __init__(self, name: str, in_key: NestedKey, out_key: NestedKey, dt: float = 1.0,
                 init: float = 0.0, alarm_keys: list[NestedKey] | None = None) -> None:
        super().__init__(name, in_key, out_key, alarm_keys)
        self.dt, self.init = float(dt), float(init)

    def init_state(self, frame: Frame) -> dict[str, Tensor]:
        return {"x": _zeros_like_input(frame, self.inputs[0]) + self.init}

    def compute(self, frame: Frame, state: dict, cycle: Cycle) -> None:
        x = state["x"] + self.dt * frame.read(self.inputs[0])
        state["x"] = x
        frame.write(self.outputs[0], x)

    def describe(self) -> str:
        return f"integrator dt={self.dt:g}"


class PID(Block):
    """Discrete PID ``u_k = kp e_k + ki I_k + kd (e_k - e_{k-1}) / dt`` with
    ``I_k = I_{k-1} + e_k dt``; at episode start ``I_{-1} = 0`` and ``e_{-1} = e_0``."""

    has_state = True
    sync_free = True

    def __init__(self, name: str, in_key: NestedKey, out_key: NestedKey, kp: float = 1.0,
                 ki: float = 0.0, kd: float = 0.0, dt: float = 1.0,
                 alarm_keys: list[NestedKey] | None = None) -> None:
        super().__init__(name, in_key, out_key, alarm_keys)
        self.kp, self.ki, self.kd, self.dt = float(kp), float(ki), float(kd), float(dt)

    def init_state(self, frame: Frame) -> dict[str, Tensor]:
        z = _zeros_like_input(frame, self.inputs[0])
        return {"integral": z, "prev_error": z.clone()}

    def compute(self, frame: Frame, state: dict, cycle: Cycle) -> None:
        e = frame.read(self.inputs[0])
        prev = state["prev_error"]
        if cycle.any_first:  # else no element starts an episode: skip the select
            prev = torch.where(expand_mask(cycle.first, e), e, prev)
        integral = state["integral"] + e * self.dt
        u = self.kp * e + self.ki * integral + self.kd * (e - prev) / self.dt
        state["integral"] = integral
        state["prev_error"] = e
        frame.write(self.outputs[0], u)

    def describe(self) -> str:
        return f"PID kp={self.kp:g} ki={self.ki:g} kd={self.kd:g}"


class RewardAccumulator(Block):
    """Discounted sum of a reward between alarms: the reward of a higher level's option.

    ========== ================================================================
    keys       meaning
    ========== ================================================================
    in_key     reward r (current cycle; default the env reward)
    out_key    accumulated reward (defaults to the block name)
    reset_keys alarms of the previous cycle: after the output, the sum restarts
    ========== ================================================================

    Runs every cycle: ``acc += df * r; df *= gamma; output acc; if alarm: acc = 0``.
    At episode start ``acc = 0, df = 1`` and the output is 0 (no reward yet).

    mode ``"episode"`` (the original): ``df`` is NOT reset at alarms, so option k's reward is
    ``sum_t gamma^t r_t`` with t counted from the episode start; with the high level's own
    gamma = 1 the high level then optimises exactly the env's discounted return.
    mode ``"option"``: ``df = 1`` again after each alarm (discount counted from the option start).
    """

    has_state = True
    sync_free = True

    def __init__(self, name: str, in_key: NestedKey = "reward", out_key: NestedKey | None = None,
                 reset_keys: list[NestedKey] | NestedKey | None = None, gamma: float = 1.0,
                 mode: Literal["episode", "option"] = "episode") -> None:
        super().__init__(name, in_key, out_key if out_key is not None else name)
        if mode not in ("episode", "option"):
            raise GraphError(f"block '{name}': mode must be 'episode' or 'option', got {mode!r}")
        self._reset_keys = as_keys(reset_keys)
        self.gamma, self.mode = float(gamma), mode

    @property
    def reset_keys(self) -> list[tuple[str, ...]]:
        return self._reset_keys

    def init_state(self, frame: Frame) -> dict[str, Tensor]:
        z = _zeros_like_input(frame, self.inputs[0])
        return {"acc": z, "df": torch.ones_like(z)}

    def compute(self, frame: Frame, state: dict, cycle: Cycle) -> None:
        r = frame.read(self.inputs[0])
        acc = state["acc"] + state["df"] * r
        df = state["df"] * self.gamma
        if cycle.any_first:  # else no element starts an episode: skip the selects
            first = expand_mask(cycle.first, r)
            acc = torch.where(first, torch.zeros_like(r), acc)
            df = torch.where(first, torch.ones_like(r), df)
        frame.write(self.outputs[0], acc)
        if self._reset_keys:
            alarm = expand_mask(cycle.alarm(self._reset_keys), r)
            acc = torch.where(alarm, torch.zeros_like(acc), acc)
            if self.mode == "option":
                df = torch.where(alarm, torch.ones_like(df), df)
        state["acc"] = acc
        state["df"] = df

    def describe(self) -> str:
        return f"accumulator gamma={self.gamma:g} ({self.mode})"
