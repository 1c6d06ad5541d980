"""The observed ego measurements a policy may read beside its world-model input (`PolicyConfig.obs_measurements`).

Every Bench2Drive agent receives the ego speed, the route command and the next target point with the cameras
(`CameraObservation`); planners such as TCP or TransFuser feed them to the planner directly. The world model encodes
them too, but at demo scale its state keeps little of them (the measurement head decodes the target point's lateral
offset with R^2 0.23 and the speed with R^2 0.32 on the demo data, BENCHMARKS.md), so a policy that has to find the
route's turn through the latent state misses junction turns and exits. With `obs_measurements=True` the policy input
is [world-model input; m_t]:

- in closed loop (the driving agent, GRPO rollouts) m_t is the step's observation;
- on the expert steps of the expert-action term it is the logged observation of that step;
- in imagination it is the start step's observation, held over the tau imagined steps (zero-order hold: over
  tau = 6 steps = 0.6 s the logged target point's lateral offset keeps R^2 0.89 and the speed 0.98 against their
  later values, where the measurement head's decoding of imagined states would give ~0.2–0.3).

    m_t = [speed / 10;  clip(target_point / 5, -12, 12);  one_hot(command, 6)]      (9 numbers)

The target point is scaled by 1/5 (not the encoder's 1/20) so its typical lateral offset is O(0.5), not O(0.1).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..world_model.measurements import D_MEAS, measurement_vector

TARGET_POINT_GAIN = 4.0  # measurement_vector scales the target point by 1/20; the policy reads it at 1/5
_SCALE = torch.tensor([1.0, TARGET_POINT_GAIN, TARGET_POINT_GAIN] + [1.0] * (D_MEAS - 3))


def observed_measurements(speed: Tensor, command: Tensor, target_point: Tensor) -> Tensor:
    """speed (...,) m/s, command (...,) int 0..5, target_point (..., 2) metres -> the policy's (..., 9) vector m_t."""
    return measurement_vector(speed, command, target_point) * _SCALE.to(target_point.device)


def with_observed(x: Tensor, meas: Tensor | None) -> Tensor:
    """[x; m_t] (meas given) or x (meas None: the policy reads no measurements). Leading shapes must agree up to
    broadcasting of meas over x's leading time axis."""
    if meas is None:
        return x
    if meas.shape[-1] != D_MEAS:
        raise ValueError(f"observed measurements have {meas.shape[-1]} numbers per step; expected {D_MEAS}")
    return torch.cat([x, meas.expand(*x.shape[:-1], D_MEAS).to(x.dtype)], -1)


__all__ = ["TARGET_POINT_GAIN", "observed_measurements", "with_observed", "D_MEAS"]
