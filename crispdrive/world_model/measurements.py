"""Ego measurements as part of the observation o_t: speed, route command and next target point.

Bench2Drive hands every camera-only agent these three (our `CameraObservation` holds them); the paper's encoder
equations name only the cameras. Without them the latent state cannot know which way the route turns at a junction,
and the reward head cannot read the ego's speed that r_smooth scores. We therefore encode them beside the cameras,
v_t = W_v[f^(1); ...; f^(N); E_meas(m_t)], and reconstruct them from the heads' features (a small MLP, MSE), so the
imagined states carry their evolution too (docs/design.md, "ego measurements"). `use_measurements=False` gives the
paper's cameras-only encoder.

    m_t = [speed / 10;  clip(target_point / 20, -3, 3);  one_hot(command, 6)]      (9 numbers)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

NUM_COMMANDS = 6
D_MEAS = 3 + NUM_COMMANDS
MEAS_KEYS = ("speed", "command", "target_point")
SPEED_SCALE = 10.0  # m/s per unit of the vector's speed entry


def measurement_vector(speed: Tensor, command: Tensor, target_point: Tensor) -> Tensor:
    """speed (...,) or (..., 1) m/s; command (...,) int 0..5; target_point (..., 2) metres -> (..., 9)."""
    if speed.dim() == command.dim() + 1:
        speed = speed.squeeze(-1)
    if target_point.shape[-1] != 2 or target_point.shape[:-1] != command.shape or speed.shape != command.shape:
        raise ValueError(f"measurements: speed {tuple(speed.shape)}, command {tuple(command.shape)} and "
                         f"target_point {tuple(target_point.shape)} do not describe the same steps (target_point "
                         "needs a trailing 2)")
    cmd = command.long()
    if cmd.numel() and (cmd.min() < 0 or cmd.max() >= NUM_COMMANDS):
        raise ValueError(f"measurements: command values must be in 0..{NUM_COMMANDS - 1}, got "
                         f"{int(cmd.min())}..{int(cmd.max())}")
    for name, t in (("speed", speed), ("target_point", target_point)):
        if not torch.isfinite(t.float()).all():
            raise ValueError(f"measurements: {name} contains NaN or infinity")
    return torch.cat([speed.float()[..., None] / SPEED_SCALE, (target_point.float() / 20.0).clamp(-3, 3),
                      F.one_hot(cmd, NUM_COMMANDS).float()], -1)


class MeasurementEncoder(nn.Module):
    def __init__(self, d_out: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(D_MEAS, 64), nn.SiLU(), nn.Linear(64, d_out))

    def forward(self, m: Tensor) -> Tensor:
        return self.net(m)


def with_decoded_measurements(features: Tensor, head: nn.Module | None) -> Tensor:
    """policy_input="features_meas": the head features followed by the measurement head's decoding of them
    (speed, target point, command as m_t encodes them). The same readout in imagination (where no measurement is
    observed) and in closed loop, so the policy reads the route goal explicitly (docs/design.md)."""
    if head is None:
        raise ValueError("policy_input='features_meas' needs a world model trained with use_measurements=true "
                         "(it decodes the ego measurements from the model state)")
    return torch.cat([features, head(features)], -1)
