"""HCGL environments: natively batched TorchRL envs, gymnasium versions, rendering.

Importing this package registers the gymnasium ids ``hcgl/ShipSteering-v0`` (kwarg
``small``), ``hcgl/ShipSteeringBig-v0`` and ``hcgl/SegwayLinearMotion-v0``.

Rendering (matplotlib, imported lazily): ``envs.render.render_ship_trajectories`` and
``envs.render.render_segway_trajectories``.
"""

from envs.base import BatchedEnv, run_count
from envs.gym_registration import (
    SEGWAY_ID,
    SHIP_BIG_ID,
    SHIP_ID,
    SegwayLinearMotionGym,
    ShipSteeringGym,
    register_envs,
)
from envs.gym_wrap import make_gym_env
from envs.segway import SegwayLinearMotion, segway_consts, segway_integrate
from envs.ship_steering import ShipSteering, ship_consts, ship_substeps, wrap_angle

register_envs()

__all__ = [
    "BatchedEnv",
    "SEGWAY_ID",
    "SHIP_BIG_ID",
    "SHIP_ID",
    "SegwayLinearMotion",
    "SegwayLinearMotionGym",
    "ShipSteering",
    "ShipSteeringGym",
    "make_gym_env",
    "register_envs",
    "run_count",
    "segway_consts",
    "segway_integrate",
    "ship_consts",
    "ship_substeps",
    "wrap_angle",
]
