"""A scripted gate-to-gate pilot: slow, robust, and a smoke-test pilot for every pipeline.

It flies a carrot along each gate's axis: the carrot stays behind the gate plane while the drone
is off the axis (by ``align_gain`` times the lateral error) and moves through the gate once the
drone is lined up. A velocity loop turns the carrot into an acceleration, a geometric attitude
loop turns that into collective thrust and body rates. It reads the full state (privileged), not
the policy's observation.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from controllers.base import ControllerInput
from controllers.baseline_config import BaselineConfig
from controllers.registry import ControllerRequest, PreparedController
from sim.drone import DroneSpec
from sim.quadrotor import GRAVITY_MPS2, rotation_matrix
from sim.track import TrackGeometry


class BaselinePilot:
    """Batched scripted pilot; ``act`` returns actions in [-1, 1]^4."""

    name = "baseline"

    def __init__(self, track: TrackGeometry, drone: DroneSpec, config: BaselineConfig | None = None) -> None:
        self.track = track
        self.config = config or BaselineConfig()
        self.collective_max_mps2 = drone.thrust_max_total_n / drone.mass_kg
        self.rate_limit_radps = torch.tensor(drone.body_rate_limit_radps, dtype=track.center_world_m.dtype)

    def reset(self, mask: Tensor | None = None) -> None:  # stateless
        return None

    def carrot(self, p_world: Tensor, next_gate: Tensor) -> Tensor:
        """[N, 3] the point the pilot flies towards."""
        cfg = self.config
        centre = self.track.center_world_m[next_gate]
        world_from_gate = self.track.world_from_gate[next_gate]  # [N, 3, 3]
        rel = torch.einsum("nji,nj->ni", world_from_gate, p_world - centre)
        lateral = rel[:, 1:].norm(dim=-1)
        bound = (cfg.lookahead_m - cfg.align_gain * (lateral - 0.15).clamp_min(0.0)).clamp_min(-cfg.max_backoff_m)
        along = torch.minimum(rel[:, 0] + cfg.lookahead_m, bound)
        carrot = centre + along[:, None] * world_from_gate[:, :, 0]
        low = self.track.arena_min_m + 1.0
        low = torch.cat((low[:2], low.new_tensor([cfg.min_altitude_m])))
        return torch.maximum(torch.minimum(carrot, self.track.arena_max_m - 1.0), low)

    def act(self, inputs: ControllerInput) -> Tensor:
        cfg = self.config
        state = inputs.state
        p, v = state.p_world_m, state.v_world_mps
        to_carrot = self.carrot(p, inputs.next_gate) - p
        v_des = to_carrot * cfg.position_gain_per_s
        v_des = v_des * (cfg.max_speed_mps / v_des.norm(dim=-1, keepdim=True).clamp_min(cfg.max_speed_mps))
        accel = cfg.velocity_gain_per_s * (v_des - v)
        accel[:, 2] += GRAVITY_MPS2
        # limit the tilt: keep the vertical part, shrink the horizontal part
        max_h = accel[:, 2:].clamp_min(1.0) * math.tan(math.radians(cfg.max_tilt_deg))
        h = accel[:, :2].norm(dim=-1, keepdim=True)
        accel = torch.cat((accel[:, :2] * (max_h / h.clamp_min(1e-6)).clamp(max=1.0), accel[:, 2:].clamp_min(1.0)), -1)
        z_des = accel / accel.norm(dim=-1, keepdim=True)
        yaw = torch.atan2(to_carrot[:, 1], to_carrot[:, 0])
        x_c = torch.stack((torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)), -1)
        y_des = torch.linalg.cross(z_des, x_c)
        y_des = y_des / y_des.norm(dim=-1, keepdim=True)
        x_des = torch.linalg.cross(y_des, z_des)
        r_des = torch.stack((x_des, y_des, z_des), -1)  # world_from_desired
        r = rotation_matrix(state.q_world_from_body_xyzw)
        e = 0.5 * (r_des.transpose(1, 2) @ r - r.transpose(1, 2) @ r_des)
        e_vee = torch.stack((e[:, 2, 1], e[:, 0, 2], e[:, 1, 0]), -1)
        rates = -cfg.attitude_gain_per_s * e_vee
        collective = (accel * r[:, :, 2]).sum(-1)  # thrust along the current body z
        action_thrust = collective / self.collective_max_mps2 * 2 - 1
        action_rates = rates / self.rate_limit_radps
        return torch.cat((action_thrust[:, None], action_rates), -1).clamp(-1.0, 1.0)



def prepare(request: ControllerRequest) -> PreparedController:
    """The ``baseline`` controller type's factory (controllers.registry)."""

    def build(env) -> BaselinePilot:
        pilot = BaselinePilot(env.track, env.drone, request.params)
        pilot.name = request.name
        return pilot

    return PreparedController(build=build)


__all__ = ["BaselineConfig", "BaselinePilot", "prepare"]
