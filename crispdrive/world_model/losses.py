"""The world-model objective L_w (paper Sec. III-B-1) as small pure functions plus one function that assembles it.

    L_w = E sum_t [ -log p(gamma_t | z~_t) + alpha_r ||r^_t - r_t||^2 + alpha_o ||I^_t - I_t||^2
                    + beta_1 KL[q_ego || p_ego] + beta_2 KL[q_env || p_env] ]  - beta_rel/(T N) sum BCE(rho, y)

The reward target r_t is recomputed from the logged raw reward quantities under a style configuration alpha sampled
per sequence, so the reward head learns r(s, a; alpha) from one episode rescored for many alpha.

Two additions, each switchable: with ego measurements, alpha_m ||m^_t - m_t||^2 (measurements.py); with
alpha_lead > 0, alpha_lead ||Road(e_t) - [d_lead/40; d_near/30]||^2 from privileged road-user records
(road_users.py; 0 = the paper's L_w). With alpha_motion > 0, the imagined ego-motion term
(`imagined_motion_loss`): the measurement head's speed and target point decoded from a `motion_horizon`-step prior
rollout under the recorded actions, against the recorded ones (0 = the paper's L_w).

What I_t is depends on the reconstruction path (`cfg.recon_target`, docs/design.md "Reconstruction target"): on the
latent path (`LatentRecon`, the default) the observations are the cached VAE latent maps and I_t is that latent map;
on the pixel path (`crispdrive.world_model.pixels.PixelRecon`) the VAE encoder turns the raw frames into the latent
maps the model observes, the decoder head's latent map goes through the VAE decoder, and I_t is the frame in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.reward import reward_from_raw
from ..core.style import StyleSpace
from ..data.timescale import SUBSTEP_VALID
from ..core.reward import RAW_NAMES
from ..utils.distributed import batch_rand
from .agent_map import SEMANTIC_KEY, agent_cells, agent_map_bce, cell_weights
from .masked import masked_mean, step_mask
from .measurements import measurement_vector
from .relevance import relevance_bce
from .road_users import lead_step_weights, road_targets
from .state import Gaussian


def kl_with_free_nats(post: Gaussian, prior: Gaussian, free_nats: float, mask: Tensor | None = None) -> Tensor:
    """Mean over batch and time of max(KL(q || p), free_nats); KL summed over latent dimensions."""
    kl = post.kl(prior)
    return masked_mean(torch.clamp(kl, min=free_nats) if free_nats > 0 else kl, mask)


def mse(pred: Tensor, target: Tensor, mask: Tensor | None = None, weight: Tensor | None = None) -> Tensor:
    """Squared error summed over all but the leading (time, batch) dims, averaged over those; `weight` (broadcast to
    the error) weighs each element first (the road-user cells, agent_map.cell_weights)."""
    err = (pred - target) ** 2
    if weight is not None:
        err = err * _to_size(weight, err.shape[-2:])
    return masked_mean(err.flatten(2).sum(-1), mask)


def _to_size(weight: Tensor, hw: tuple[int, int]) -> Tensor:
    """Cell weights (..., h, w) repeated to a finer grid hw (the pixel path weighs pixels by their latent cell)."""
    h, w = weight.shape[-2:]
    if (h, w) == tuple(hw):
        return weight
    if hw[0] % h or hw[1] % w:
        raise ValueError(f"cell weights of {h}x{w} do not tile a {hw[0]}x{hw[1]} reconstruction")
    return weight.repeat_interleave(hw[0] // h, -2).repeat_interleave(hw[1] // w, -1)


def terminal_weights(cont: Tensor, terminal_weight: float) -> Tensor:
    """Per-step loss weights: `terminal_weight` on terminal steps (cont = 0), 1 elsewhere (docs/design.md,
    "Terminal steps")."""
    return 1.0 + (float(terminal_weight) - 1.0) * (1.0 - cont)


def continuation_nll(logits: Tensor, cont: Tensor, terminal_weight: float = 1.0, mask: Tensor | None = None) -> Tensor:
    """Binary cross-entropy of the continuation logits, terminal steps weighted by `terminal_weight` (1 = plain)."""
    if terminal_weight == 1.0 and mask is None:
        return F.binary_cross_entropy_with_logits(logits, cont)
    nll = F.binary_cross_entropy_with_logits(logits, cont, reduction="none")
    return masked_mean(nll if terminal_weight == 1.0 else terminal_weights(cont, terminal_weight) * nll, mask)


def reward_mse(pred: Tensor, target: Tensor, cont: Tensor, terminal_weight: float = 1.0,
               mask: Tensor | None = None) -> Tensor:
    """Squared error of the reward head, terminal steps (where a collision's r_col lands) weighted alike."""
    err = (pred - target) ** 2
    return masked_mean(err if terminal_weight == 1.0 else terminal_weights(cont, terminal_weight) * err, mask)


def label_grid(grid: Tensor, n_reg: int) -> Tensor:
    """BEV label grid (…, G, G) -> (…, n_reg) aligned with the latent map: max-pooled when n_reg < G*G."""
    g = grid.shape[-1]
    side = int(round(n_reg ** 0.5))
    if side * side != n_reg or g % side:
        raise ValueError(f"n_reg={n_reg} must be a square whose side divides the label grid size {g}")
    k = g // side
    x = grid.float().reshape(-1, 1, g, g)
    if k > 1:
        x = F.max_pool2d(x, k)
    return x.reshape(*grid.shape[:-2], n_reg)


def relevance_targets(batch: dict, kind: str, n_reg: int, generator: torch.Generator | None = None) -> Tensor | None:
    """Region labels for the chosen supervision (Table 4 (d)-(g)); None for unsupervised variants."""
    if kind == "none":
        return None
    needed = {"dist": ["rel_grid_dist"], "ttc": ["rel_grid_ttc"], "dist_ttc": ["rel_grid_dist", "rel_grid_ttc"],
              "random": ["rel_grid_dist", "rel_grid_ttc"]}[kind]
    missing = [k for k in needed if k not in batch]
    if missing:
        raise ValueError(f"relevance_labels={kind!r} needs {missing} in the data; this dataset has none "
                         "(collect with crispdrive collect, or choose relevance_labels='none')")
    if kind == "dist":
        y = label_grid(batch["rel_grid_dist"], n_reg)
    elif kind == "ttc":
        y = label_grid(batch["rel_grid_ttc"], n_reg)
    else:
        y = torch.maximum(label_grid(batch["rel_grid_dist"], n_reg), label_grid(batch["rel_grid_ttc"], n_reg))
    if kind == "random":  # same marginal rate as the real labels, positions shuffled
        rate = y.mean().clamp(0.01, 0.99)
        y = (batch_rand(tuple(y.shape), generator).to(y.device) < rate).float()  # CPU generator, any device
    return y


def batch_agent_cells(batch: dict, hw: int, device: torch.device | str = "cpu") -> Tensor:
    """The road-user cells (T, B, N, hw, hw) on `device` of a batch's semantic masks (agent_map.agent_cells; the
    masks are moved first, so the lookup runs there); a clear error when the data has no masks."""
    if SEMANTIC_KEY not in batch:
        raise ValueError("alpha_agent_map / agent_recon_weight > 0 need the cameras' semantic masks in the data "
                         f"(step key {SEMANTIC_KEY!r}): collect with crispdrive collect --semantic, or set both to 0")
    return agent_cells(batch[SEMANTIC_KEY].to(device), hw).transpose(0, 1)


def batch_measurements(batch: dict) -> Tensor:
    """The ego measurement vectors (B, T, 9) of a batch; a clear error when the data lacks them."""
    missing = [k for k in ("speed", "command", "target_point") if k not in batch]
    if missing:
        raise ValueError(f"use_measurements=True needs {missing} in the data (recorded by crispdrive collect); "
                         "or set use_measurements=false")
    return measurement_vector(batch["speed"], batch["command"], batch["target_point"])


class LatentRecon:
    """Reconstruction path of `recon_target="latent"`: the batch holds cached VAE latents (`lat_mean`), the model
    observes them as they are, and the decoder head's latent map is compared with them (VAE-latent space)."""

    def observations(self, batch: dict) -> tuple[Tensor, Tensor]:
        """(latents (B, T, N, C, h, w) the model observes, reconstruction target (T, B, ...))."""
        lat = batch["lat_mean"].float()
        return lat, lat.transpose(0, 1)

    def render(self, lat_hat: Tensor) -> Tensor:
        """Decoder-head latent maps (T, B, N, C, h, w) -> the prediction compared with the target."""
        return lat_hat


def reward_targets(batch: dict, style: StyleSpace, b: int, device: torch.device,
                   generator: torch.Generator | None) -> tuple[Tensor, Tensor, Tensor]:
    """A style configuration sampled per sequence and the targets of the reward and continuation heads:
    (normalised alpha (B, 5), reward rescored from the raw quantities (T, B), continuation (T, B))."""
    s = batch_rand((b,), generator)  # this rank's rows of the global batch's draws under torchrun
    alpha = torch.as_tensor(style.alpha(s.numpy()), dtype=torch.float32)
    alpha_norm = torch.as_tensor(style.normalise(alpha.numpy()), dtype=torch.float32).to(device)
    alpha = alpha.to(device)  # drawn on the CPU (the generator's device), used where the batch is
    raw = {k: batch[f"rt_{k}"].float() for k in RAW_NAMES}
    sub = batch.get(SUBSTEP_VALID)
    if sub is None:  # one control step per model step
        r_target = reward_from_raw(raw, alpha, style.shared)
    else:  # (B, T, stride) control steps per model step: the reward of each, summed over the model step's interval
        shape = sub.shape
        r = reward_from_raw({k: v.reshape(shape[0], -1) for k, v in raw.items()}, alpha, style.shared)
        r_target = (r.view(shape) * sub.to(r.dtype)).sum(-1)
    r_target = r_target.transpose(0, 1)
    cont_target = (~batch["is_terminal"].bool()).float().transpose(0, 1)
    return alpha_norm, r_target, cont_target


def lead_targets(cfg, batch: dict, device) -> tuple[Tensor | None, Tensor | None]:
    """The lead readout's targets (T, B, 2) and step weights (T, B) or None (road_users.py), both None when
    alpha_lead = 0."""
    if cfg.loss.alpha_lead <= 0:
        return None, None
    weight = lead_step_weights(batch, cfg.loss.lead_static_weight)
    return road_targets(batch).to(device), None if weight is None else weight.to(device)


def head_terms(model, feats: Tensor, e_ext: Tensor, render, recon_target: Tensor, c_alpha: Tensor, r_target: Tensor,
               cont_target: Tensor, meas: Tensor | None, road: Tensor | None = None,
               mask: Tensor | None = None, cells: Tensor | None = None,
               road_weight: Tensor | None = None) -> dict[str, Tensor]:
    """The heads' terms of L_w on one path's features (T, B, d_e): reconstruction (through `render`), reward,
    continuation, with measurements their reconstruction and, with `road` targets (T, B, 2; alpha_lead > 0), the
    auxiliary lead / nearest road-user readout (its steps weighted by `road_weight` (T, B) when given:
    road_users.lead_step_weights); with `cells` (T, B, N, h, w; agent_map.agent_cells) the road-user
    map's terms (the map's BCE when the decoder draws it, road-user cells weighted in the reconstruction). Shared by
    every world model with these heads."""
    t, b = feats.shape[:2]
    cfg = model.cfg
    w_term = float(cfg.terminal_weight)
    lat_hat, map_logits = model.decoder.decode(feats.flatten(0, 1), e_ext)
    weight = cell_weights(cells, cfg.agent_recon_weight) if cells is not None and cfg.agent_recon_weight > 0 else None
    out = {"recon": mse(render(lat_hat.view(t, b, *lat_hat.shape[1:])), recon_target, mask, weight),
           "reward": reward_mse(model.reward(feats, c_alpha), r_target, cont_target, w_term, mask),
           "cont": continuation_nll(model.cont(feats), cont_target, w_term, mask)}
    if meas is not None:
        out["meas"] = mse(model.meas_head(feats), meas.transpose(0, 1), mask)
    if road is not None:
        pred = model.road_head(feats)
        out["lead"] = mse(pred, road, mask) if road_weight is None \
            else masked_mean(((pred - road) ** 2).sum(-1) * road_weight, mask)
    if cells is not None and map_logits is not None:
        out["agents"] = agent_map_bce(map_logits.view(t, b, *map_logits.shape[1:]), cells, mask)
    return out


def weighted_heads(cfg, heads: dict[str, Tensor]) -> Tensor:
    """alpha_o * recon + alpha_r * reward + continuation (+ alpha_m * measurements) (+ alpha_lead * lead readout)
    (+ alpha_agent_map * road-user map)."""
    total = cfg.alpha_o * heads["recon"] + cfg.alpha_r * heads["reward"] + heads["cont"]
    total = total + cfg.alpha_m * heads["meas"] if "meas" in heads else total
    total = total + cfg.alpha_lead * heads["lead"] if "lead" in heads else total
    return total + cfg.alpha_agent_map * heads["agents"] if "agents" in heads else total


MOTION_SCALES = (10.0, 20.0, 20.0)  # m/s and m per unit of the measurement vector's speed and target point entries
MOTION_CONTEXT = 8  # observed steps opening e~'s causal prefix before an imagined rollout (as PPO's starts)


def motion_error(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """The imagined-motion error: pred, target (H, B, >= 3) measurement vectors (measurements.measurement_vector),
    of which the speed and the target point's (x, y) are compared in physical units (m/s, m: `MOTION_SCALES`),
    squared, summed over the three and averaged over the (H, B) steps `mask` marks (all when None)."""
    scale = torch.tensor(MOTION_SCALES, dtype=pred.dtype, device=pred.device)
    err = (((pred[..., :3] - target[..., :3]) * scale) ** 2).sum(-1)
    return masked_mean(err, mask)


def imagined_motion_loss(model, traj, batch: dict, meas: Tensor, mask: Tensor | None, horizon: int,
                         generator: torch.Generator | None = None) -> Tensor | None:
    """The imagined ego-motion term (NOT in the paper; `loss.alpha_motion`, docs/design.md "Imagined ego motion"):
    from the posterior state at one start step s per batch (drawn from `generator`; at least MOTION_CONTEXT - 1 steps
    into the window where it is long enough), the prior imagines `horizon` model steps under the *recorded* actions
    (a_s .. a_{s+H-1}, i.e. prev_action of steps s+1 .. s+H) and the measurement head must decode, from the imagined
    states, the speed and target point recorded at s+1 .. s+H (`motion_error`). The one-step prior path's measurement
    term cannot teach this: a model step's steering moves the target point by ~0.8 m against its 3.3 m spread, a
    0.002 share of a term the one-hot command dominates, while over 3 s the imagined target point must follow the
    steering by metres. None when the window is too short for one rollout.
    traj: the time-major `Trajectory` of `model.observe`; meas (B, T, 9); mask (T, B) or None."""
    t = meas.shape[1]
    if t < horizon + 1:
        return None
    lo, hi = min(MOTION_CONTEXT - 1, t - horizon - 1), t - horizon - 1
    start = lo + int(torch.randint(hi - lo + 1, (1,), generator=generator)) if hi > lo else lo
    actions = batch["prev_action"][:, start + 1:start + 1 + horizon].float().transpose(0, 1)  # (H, B, 2)
    dec = model.imagine(traj, start, horizon, actions=actions, context=min(MOTION_CONTEXT, start + 1))
    target = meas[:, start + 1:start + 1 + horizon].transpose(0, 1)
    m = None
    if mask is not None:  # a step counts where it and the start are real steps of the window
        m = mask[start + 1:start + 1 + horizon] * mask[start][None]
    return motion_error(model.meas_head(dec.features), target, m)


@dataclass
class LossOutput:
    """L_w (`total`, with its graph) and its named terms as detached 0-d tensors on the loss's device (`values`:
    the trainer logs them without a host sync per term); `terms` reads them as floats."""

    total: Tensor
    values: dict[str, Tensor]

    @property
    def terms(self) -> dict[str, float]:
        if not self.values:
            return {}
        names = list(self.values)
        return dict(zip(names, torch.stack([self.values[k].float() for k in names]).tolist()))


def world_model_loss(model, batch: dict, style: StyleSpace, generator: torch.Generator | None = None,
                     recon: LatentRecon | None = None) -> LossOutput:
    """Assemble L_w for one batch of windows (B, T, ...).

    `recon` is the reconstruction path: None or `LatentRecon()` for a batch from the latent cache, a
    `pixels.PixelRecon` (which holds the trainable VAE) for a batch of raw `images`."""
    cfg = model.cfg
    recon = recon if recon is not None else LatentRecon()
    lat, recon_target = recon.observations(batch)
    b, t = lat.shape[:2]
    ext = batch["extrinsics"].float()
    meas = batch_measurements(batch) if cfg.use_measurements else None
    road, road_w = lead_targets(cfg, batch, lat.device)
    cells = batch_agent_cells(batch, model.latent_hw, lat.device) if cfg.uses_agent_map else None
    traj = model.observe(lat, ext, batch["prev_action"].float(), batch["is_first"].bool(), meas)
    alpha_norm, r_target, cont_target = reward_targets(batch, style, b, lat.device, generator)
    c_alpha = model.style_embedding(alpha_norm)[None].expand(t, -1, -1)
    e_ext = model.encoder.ext(ext[0] if ext.dim() == 4 else ext)
    y = relevance_targets(batch, cfg.relevance.labels, cfg.n_reg, generator) if cfg.relevance.kind == "decomposed" \
        else None
    mask = step_mask(batch)
    terms: dict[str, Tensor] = {}
    total = torch.zeros((), device=lat.device)
    for path, weight in (("post", cfg.posterior_head_weight), ("prior", cfg.prior_head_weight)):
        if weight <= 0:
            continue
        z_ego, z_env = (traj.z_ego, traj.z_env) if path == "post" else (traj.zr_ego, traj.zr_env)
        dec = model.decide(z_ego, z_env, traj.h_ego, traj.h_env)
        feats = dec.features
        heads = head_terms(model, feats, e_ext, recon.render, recon_target, c_alpha, r_target, cont_target, meas,
                           road, mask, cells, road_w)
        terms.update({f"{path}/{k}": v for k, v in heads.items()})
        total = total + weight * weighted_heads(cfg, heads)
        if y is not None and dec.rho is not None:
            rel_mask = None if mask is None else mask[..., None].expand_as(dec.rho).flatten(0, 1)
            l_rel = relevance_bce(dec.rho.flatten(0, 1), y.transpose(0, 1).flatten(0, 1), rel_mask)
            terms[f"{path}/relevance"] = l_rel
            total = total + weight * cfg.beta_rel * l_rel
    if cfg.loss.alpha_motion > 0 and meas is not None:
        l_mot = imagined_motion_loss(model, traj, batch, meas, mask, cfg.loss.motion_horizon, generator)
        if l_mot is not None:
            terms["motion"] = l_mot
            total = total + cfg.loss.alpha_motion * l_mot
    kl_ego = kl_with_free_nats(traj.post_ego, traj.prior_ego, cfg.free_nats, mask)
    kl_env = kl_with_free_nats(traj.post_env, traj.prior_env, cfg.free_nats, mask)
    terms["kl_ego"], terms["kl_env"] = kl_ego, kl_env
    total = total + cfg.beta_1 * kl_ego + cfg.beta_2 * kl_env
    terms["total"] = total
    return LossOutput(total, {k: v.detach() for k, v in terms.items()})
