"""A small segmentation network for camera frames, trained on the simulator's semantic masks; its pooled encoder
features are the project's offline frame feature extractor for FID/FVD ("crispdrive-seg features", NOT Inception).

Classes. The renderer writes ``crispdrive.sim.scene.Semantic`` ids into each camera's mask (``crispdrive collect
--semantic``); they are grouped into five classes (``SEMANTIC_TO_CLASS``):

    0 background      Semantic.BACKGROUND (ground plane and sky)
    1 road            Semantic.ROAD
    2 lane_marking    Semantic.LANE_MARKING (white and yellow markings, stop lines)
    3 agent           Semantic.VEHICLE (cars, emergency vehicles and their light bars, parked / crashed cars) and
                      Semantic.PEDESTRIAN — the agents of NTA-IoU
    4 static_object   Semantic.TRAFFIC_LIGHT, Semantic.OBSTACLE (cones, warning triangles), Semantic.TRAFFIC_SIGN

Ids the simulator does not define are counted as background.

Network (``SegNet``, a U-Net-lite, GroupNorm everywhere so a frame's output never depends on its batch): a two-conv
stem at full resolution (width w), two stride-2 levels (2w, 4w; the last with a dilated conv for context), two
upsampling levels with skip connections, a 1x1 classifier. Input: float frames (B, 3, H, W) in [0, 1]; frames of
another size than the network's ``image_size`` are resized bilinearly first (so imagined frames at the world model's
VAE size and real frames at the dataset's size both work). ``features(x)`` is the global average of the bottleneck
map, (B, 4w) — the frame embedding used for FID when no Inception weights are given.

Training (``train_segmenter``): random frames of the dataset's episodes that have ``semantic`` masks, cross-entropy
with class weights 1/sqrt(class frequency) (lane markings and agents cover about 1 % of the pixels each), Adam with
a cosine learning-rate decay, and augmentations — horizontal flips, a brightness jitter and, on half the frames, a
2x blur (average-pool then bilinear upsampling) so that the blurrier frames a world model decodes are in the
training distribution. Every draw is a function of ``seed``. About one episode in ten (at least one when there are
two or more) is held out for the validation IoUs recorded in the meta. The result is written atomically as
``PATH.safetensors`` (weights; the meta JSON in the file's metadata) and ``PATH.json`` (the same meta, for people).
The meta records a digest of the weights (dtype, shape and bytes of each tensor); ``load_segmenter`` recomputes it
and refuses a file that does not match or does not parse (``SegmenterCorruptError``, a ``CorruptCheckpointError``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..sim.scene import ROAD_USER_CLASSES, Semantic
from ..utils.atomic import atomic_write_bytes
from ..utils.checkpoint import CorruptCheckpointError

__all__ = [
    "SEG_FORMAT",
    "SEG_FORMAT_VERSION",
    "EXTRACTOR_LABEL",
    "CLASS_NAMES",
    "CLASS_MEMBERS",
    "AGENT",
    "LANE_MARKING",
    "SEMANTIC_TO_CLASS",
    "SegmenterConfig",
    "SegmenterFileError",
    "SegmenterCorruptError",
    "SegNet",
    "group_semantic",
    "iou_counts",
    "iou_from_counts",
    "train_segmenter",
    "save_segmenter",
    "load_segmenter",
]

SEG_FORMAT = "crispdrive-segmenter"
SEG_FORMAT_VERSION = 1
EXTRACTOR_LABEL = "crispdrive-seg (project-trained, not Inception)"

CLASS_NAMES = ("background", "road", "lane_marking", "agent", "static_object")
CLASS_MEMBERS: dict[str, tuple[str, ...]] = {
    "background": ("BACKGROUND",),
    "road": ("ROAD",),
    "lane_marking": ("LANE_MARKING",),
    "agent": tuple(c.name for c in ROAD_USER_CLASSES),
    "static_object": ("TRAFFIC_LIGHT", "OBSTACLE", "TRAFFIC_SIGN"),
}
LANE_MARKING = CLASS_NAMES.index("lane_marking")
AGENT = CLASS_NAMES.index("agent")


def _lookup() -> np.ndarray:
    lut = np.zeros(256, np.uint8)  # ids the simulator does not define: background
    seen = set()
    for c, name in enumerate(CLASS_NAMES):
        for member in CLASS_MEMBERS[name]:
            lut[int(Semantic[member])] = c
            seen.add(member)
    missing = {s.name for s in Semantic} - seen
    if missing:  # pragma: no cover - a new simulator class must be given a group here
        raise RuntimeError(f"segmentation: Semantic classes {sorted(missing)} are not in CLASS_MEMBERS")
    return lut


SEMANTIC_TO_CLASS = _lookup()


def group_semantic(mask) -> np.ndarray:
    """Simulator ``Semantic`` ids (uint8 array of any shape) -> class ids of ``CLASS_NAMES`` (uint8, same shape)."""
    m = np.asarray(mask)
    if m.dtype != np.uint8:
        raise ValueError(f"semantic masks must be uint8 Semantic ids, got dtype {m.dtype}")
    return SEMANTIC_TO_CLASS[m]


# ---------------------------------------------------------------------------------------------------------- IoU
def iou_counts(pred, target, n_classes: int = len(CLASS_NAMES)) -> tuple[np.ndarray, np.ndarray]:
    """Per-class (intersection, union) pixel counts, each (n_classes,) int64, of integer class maps of equal shape.

    Sum the counts over frames and divide (``iou_from_counts``) for a pooled IoU over a set of frames."""
    p = np.asarray(pred.cpu() if isinstance(pred, Tensor) else pred).astype(np.int64).ravel()
    t = np.asarray(target.cpu() if isinstance(target, Tensor) else target).astype(np.int64).ravel()
    if p.shape != t.shape:
        raise ValueError(f"pred has {p.size} pixels but target has {t.size} (shapes must match)")
    for name, x in (("pred", p), ("target", t)):
        if x.size and (x.min() < 0 or x.max() >= n_classes):
            raise ValueError(f"{name} holds class ids outside [0, {n_classes})")
    both = np.bincount(t * n_classes + p, minlength=n_classes * n_classes).reshape(n_classes, n_classes)
    inter = np.diag(both).astype(np.int64)
    union = both.sum(0) + both.sum(1) - inter
    return inter, union.astype(np.int64)


def iou_from_counts(inter: np.ndarray, union: np.ndarray) -> np.ndarray:
    """IoU per class (float64); NaN where the union is empty (the class is in neither map)."""
    inter, union = np.asarray(inter, np.float64), np.asarray(union, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), np.nan)


# -------------------------------------------------------------------------------------------------------- model
@dataclass(frozen=True)
class SegmenterConfig:
    image_size: int = 64
    width: int = 16
    n_classes: int = len(CLASS_NAMES)

    def __post_init__(self) -> None:
        if self.image_size < 8 or self.image_size % 4:
            raise ValueError(f"SegmenterConfig.image_size={self.image_size} must be a multiple of 4, >= 8")
        if self.width < 4:
            raise ValueError(f"SegmenterConfig.width={self.width} must be >= 4")
        if self.n_classes < 2:
            raise ValueError(f"SegmenterConfig.n_classes={self.n_classes} must be >= 2")

    @property
    def feature_dim(self) -> int:
        return 4 * self.width


def _block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    k, pad = (4, 1) if stride == 2 else (3, dilation)
    g = next(x for x in (8, 4, 2, 1) if cout % x == 0)
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=pad, dilation=dilation),
                         nn.GroupNorm(g, cout), nn.SiLU())


class SegNet(nn.Module):
    """U-Net-lite segmentation network; see the module docstring."""

    def __init__(self, config: SegmenterConfig | None = None, meta: dict | None = None):
        super().__init__()
        self.config = config or SegmenterConfig()
        self.meta: dict[str, Any] = dict(meta or {})
        w = self.config.width
        self.stem = nn.Sequential(_block(3, w), _block(w, w))
        self.down1 = nn.Sequential(_block(w, 2 * w, stride=2), _block(2 * w, 2 * w))
        self.down2 = nn.Sequential(_block(2 * w, 4 * w, stride=2), _block(4 * w, 4 * w, dilation=2))
        self.up1 = _block(6 * w, 2 * w)
        self.up0 = _block(3 * w, w)
        self.head = nn.Conv2d(w, self.config.n_classes, 1)

    @property
    def label(self) -> str:
        return EXTRACTOR_LABEL

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    def prepare(self, x: Tensor, name: str = "x") -> Tensor:
        """Check float frames (B, 3, H, W) in [0, 1] and resize them to the network's image_size."""
        if not isinstance(x, Tensor) or not x.is_floating_point() or x.ndim != 4 or x.shape[1] != 3:
            got = f"{x.dtype} {tuple(x.shape)}" if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{name} must be float frames (B, 3, H, W) in [0, 1], got {got}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} contains NaN or Inf")
        s = self.config.image_size
        if tuple(x.shape[-2:]) != (s, s):
            x = F.interpolate(x.float(), size=(s, s), mode="bilinear", align_corners=False,
                              antialias=bool(x.shape[-1] > s or x.shape[-2] > s))
        return x.float()

    def _encode(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        s1 = self.stem(x)
        s2 = self.down1(s1)
        return s1, s2, self.down2(s2)

    def forward(self, x: Tensor) -> Tensor:
        """Frames (B, 3, H, W) in [0, 1] -> class logits (B, n_classes, S, S) at the network's image_size S."""
        s1, s2, b = self._encode(self.prepare(x))
        u = self.up1(torch.cat([F.interpolate(b, scale_factor=2.0, mode="nearest"), s2], 1))
        u = self.up0(torch.cat([F.interpolate(u, scale_factor=2.0, mode="nearest"), s1], 1))
        return self.head(u)

    def features(self, x: Tensor) -> Tensor:
        """Frames (B, 3, H, W) in [0, 1] -> pooled bottleneck features (B, 4 * width): the FID frame embedding."""
        return self._encode(self.prepare(x))[2].mean(dim=(2, 3))

    @torch.no_grad()
    def predict(self, x: Tensor, size: tuple[int, int] | None = None) -> Tensor:
        """Class ids (B, h, w) int64; logits are resized bilinearly to ``size`` (default: the input's H, W)."""
        logits = self(x)
        size = tuple(x.shape[-2:]) if size is None else tuple(size)
        if tuple(logits.shape[-2:]) != size:
            logits = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
        return logits.argmax(1)


# -------------------------------------------------------------------------------------------------------- files
class SegmenterFileError(ValueError):
    """A segmenter file is missing, unreadable or of another format / version."""


class SegmenterCorruptError(SegmenterFileError, CorruptCheckpointError):
    """A segmenter file is unreadable, truncated or does not match its recorded weight digest."""


def _paths(path: os.PathLike | str) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix != ".safetensors":
        raise ValueError(f"segmenter path {p} must end with .safetensors")
    return p, p.with_suffix(".json")


def _digest(state: dict[str, Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        t = state[k].detach().cpu().contiguous()
        h.update(f"\0{k}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def save_segmenter(net: SegNet, path: os.PathLike | str, meta: dict | None = None) -> Path:
    """Write ``net`` atomically to ``path`` (.safetensors, meta in its metadata) and ``path``'s .json sidecar."""
    from safetensors.torch import save

    weights, sidecar = _paths(path)
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    full = {"format": SEG_FORMAT, "format_version": SEG_FORMAT_VERSION, "extractor": EXTRACTOR_LABEL,
            "config": asdict(net.config), "class_names": list(CLASS_NAMES),
            "class_members": {k: list(v) for k, v in CLASS_MEMBERS.items()}, "feature_dim": net.feature_dim,
            **(meta or {}), "digest": _digest(state)}
    blob = save(state, metadata={"format": SEG_FORMAT, "format_version": str(SEG_FORMAT_VERSION),
                                 "meta": json.dumps(full, sort_keys=True)})
    atomic_write_bytes(weights, blob)
    atomic_write_bytes(sidecar, (json.dumps(full, indent=1, sort_keys=True) + "\n").encode())
    net.meta = full
    return weights


def load_segmenter(path: os.PathLike | str, device: torch.device | str = "cpu") -> SegNet:
    """The ``SegNet`` saved at ``path`` by ``train_segmenter`` / ``save_segmenter``, in eval mode (meta in
    ``.meta``). Raises SegmenterFileError (a ValueError) naming the file and what is wrong."""
    from safetensors import safe_open

    p = Path(path)
    if p.is_dir():
        raise SegmenterFileError(f"segmenter {p} is a directory; pass the .safetensors file written by "
                                 "crispdrive train-segmenter")
    if not p.is_file():
        raise SegmenterFileError(f"segmenter {p} does not exist (train one with crispdrive train-segmenter --data "
                                 "DIR --out PATH.safetensors)")
    try:
        with safe_open(os.fspath(p), framework="pt", device="cpu") as f:
            raw = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types
        raise SegmenterCorruptError(f"segmenter {p} is unreadable ({type(e).__name__}: {e})") from e
    if raw.get("format") != SEG_FORMAT:
        raise SegmenterFileError(f"{p} is not a crispdrive segmenter (metadata format={raw.get('format')!r})")
    if raw.get("format_version") != str(SEG_FORMAT_VERSION):
        raise SegmenterFileError(f"{p} has segmenter format_version {raw.get('format_version')}; this crispdrive "
                                 f"reads {SEG_FORMAT_VERSION} (retrain it with crispdrive train-segmenter)")
    try:
        meta = json.loads(raw["meta"])
        cfg = SegmenterConfig(**meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise SegmenterCorruptError(f"{p} has malformed metadata ({type(e).__name__}: {e})") from e
    if tuple(meta.get("class_names", ())) != CLASS_NAMES:
        raise SegmenterFileError(f"{p} predicts classes {meta.get('class_names')}; this crispdrive uses "
                                 f"{list(CLASS_NAMES)} (retrain it)")
    if meta.get("digest") != _digest(state):
        raise SegmenterCorruptError(f"segmenter weights {p} do not match their recorded digest (corrupt file?)")
    net = SegNet(cfg, meta)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise SegmenterFileError(f"segmenter weights {p} do not fit the architecture in their metadata: {e}") from e
    return net.to(device).eval()


# ----------------------------------------------------------------------------------------------------- training
def _load_frames(data_dir: Path, image_size: int | None, max_frames: int, val_every: int
                 ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, Any]]:
    """(train, val) dicts of uint8 frames (N, H, W, 3) and class maps (N, S, S) from the semantic episodes."""
    from ..data.format import EpisodeReader, scan_episodes

    if not data_dir.is_dir():
        raise ValueError(f"data {data_dir}: no such dataset directory (make one with crispdrive collect --semantic)")
    recs = scan_episodes(data_dir)
    if not recs:
        raise ValueError(f"data {data_dir}: no episodes")
    sem = [r for r in recs if "semantic" in r.steps and "images" in r.steps]
    if not sem:
        raise ValueError(f"data {data_dir}: none of its {len(recs)} episodes holds semantic masks; collect the data "
                         "with crispdrive collect --semantic")
    shapes = {tuple(r.steps["images"].shape) for r in sem}
    if len(shapes) != 1:
        raise ValueError(f"data {data_dir}: episodes have different camera image shapes {sorted(shapes)}")
    n_cam, h, w, _ = shapes.pop()
    if h != w:
        raise ValueError(f"data {data_dir}: camera images are {h}x{w}; the segmenter needs square frames")
    s = h if image_size is None else int(image_size)
    if s > h or h % s:
        raise ValueError(f"image_size={s}: the dataset's {h}x{h} frames must be an integer multiple of it")
    k = h // s
    total = sum(r.length for r in sem) * n_cam
    stride = max(1, math.ceil(total / max_frames))
    # validation: n_val episodes evenly spread over the (sorted) list, the last one always among them
    n_val = max(1, len(sem) // val_every) if len(sem) >= 2 else 0
    val_idx = {len(sem) - 1 - (j * len(sem)) // n_val for j in range(n_val)}
    parts: dict[str, dict[str, list]] = {"train": {"images": [], "classes": []}, "val": {"images": [], "classes": []}}
    for i, r in enumerate(sem):
        with EpisodeReader(r.path) as rd:
            win = rd.window(0, r.length, ["images", "semantic"])
        img = win["images"].reshape(-1, h, w, 3)[::stride]
        cls = group_semantic(win["semantic"].reshape(-1, h, w)[::stride])
        if k > 1:  # area-downsample frames; centre-sample masks
            img = img.reshape(-1, s, k, s, k, 3).mean(axis=(2, 4)).round().astype(np.uint8)
            cls = cls[:, k // 2::k, k // 2::k]
        part = parts["val" if i in val_idx else "train"]
        part["images"].append(img)
        part["classes"].append(np.ascontiguousarray(cls))
    out = []
    for name in ("train", "val"):
        p = parts[name]
        out.append({"images": np.concatenate(p["images"]) if p["images"] else np.zeros((0, s, s, 3), np.uint8),
                    "classes": np.concatenate(p["classes"]) if p["classes"] else np.zeros((0, s, s), np.uint8)})
    info = {"episodes": len(sem), "episodes_without_semantic": len(recs) - len(sem), "val_episodes": len(val_idx),
            "frame_stride": stride, "source_size": h, "image_size": s, "cameras": n_cam}
    return out[0], out[1], info


def _to_tensor(images: np.ndarray, device: torch.device) -> Tensor:
    return torch.from_numpy(images).to(device).permute(0, 3, 1, 2).float().div_(255.0)


def _augment(x: Tensor, y: Tensor, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    b = x.shape[0]
    flip = torch.rand(b, generator=gen) < 0.5
    x = torch.where(flip[:, None, None, None].to(x.device), x.flip(-1), x)
    y = torch.where(flip[:, None, None].to(y.device), y.flip(-1), y)
    blur = (torch.rand(b, generator=gen) < 0.5)[:, None, None, None].to(x.device)
    soft = F.interpolate(F.avg_pool2d(x, 2), size=x.shape[-2:], mode="bilinear", align_corners=False)
    x = torch.where(blur, soft, x)
    gain = (0.85 + 0.3 * torch.rand(b, generator=gen))[:, None, None, None].to(x.device)
    return (x * gain).clamp_(0, 1), y


@torch.no_grad()
def _evaluate(net: SegNet, data: dict[str, np.ndarray], device: torch.device, batch: int = 256) -> dict[str, Any]:
    n = len(data["images"])
    inter = np.zeros(net.config.n_classes, np.int64)
    union = np.zeros_like(inter)
    net.eval()
    for i in range(0, n, batch):
        pred = net.predict(_to_tensor(data["images"][i:i + batch], device))
        a, u = iou_counts(pred, data["classes"][i:i + batch], net.config.n_classes)
        inter += a
        union += u
    net.train()
    iou = iou_from_counts(inter, union)
    return {"frames": n, "iou": {c: (None if np.isnan(v) else float(v)) for c, v in zip(CLASS_NAMES, iou)}}


def train_segmenter(data_dir: os.PathLike | str, out_path: os.PathLike | str, steps: int = 1500,
                    batch_size: int = 32, seed: int = 0, device: torch.device | str = "cpu", lr: float = 2e-3,
                    image_size: int | None = None, width: int = 16, max_frames: int = 20_000,
                    progress: bool = True) -> dict[str, Any]:
    """Train a ``SegNet`` on the semantic episodes of ``data_dir`` and save it to ``out_path`` (.safetensors).

    ``image_size`` (default: the dataset's frame size) must divide the frame size; at most ``max_frames`` frames are
    held in memory (every k-th (step, camera) frame). Returns the metrics also stored in the file's meta (final
    loss, validation IoU per class, frames, seconds)."""
    data_dir = Path(data_dir)
    _paths(out_path)  # a bad suffix fails before the work
    for name, v, lo in (("steps", steps, 1), ("batch_size", batch_size, 1), ("width", width, 4),
                        ("max_frames", max_frames, 1)):
        if not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name}={v!r} must be an integer >= {lo}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr={lr} must be a positive finite number")
    if isinstance(device, str):
        from ..utils.device import resolve_device

        device = resolve_device(device)  # auto | cpu | cuda | cuda:N
    device = torch.device(device)
    train, val, info = _load_frames(data_dir, image_size, max_frames, val_every=10)
    if len(train["images"]) == 0:
        raise ValueError(f"data {data_dir}: no training frames")
    cfg = SegmenterConfig(image_size=info["image_size"], width=width)
    torch.manual_seed(seed)
    net = SegNet(cfg).to(device).train()
    freq = np.bincount(train["classes"].ravel(), minlength=cfg.n_classes).astype(np.float64)
    freq /= freq.sum()
    weight = np.where(freq > 0, 1.0 / np.sqrt(np.maximum(freq, 1e-6)), 0.0)
    weight = weight / weight[freq > 0].mean()
    weight_t = torch.tensor(weight, dtype=torch.float32, device=device)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    n = len(train["images"])
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc="segmenter", unit="step", dynamic_ncols=True)
    losses: list[float] = []
    t0 = time.time()
    try:
        for step in range(steps):
            for g in opt.param_groups:  # cosine decay to lr / 10
                g["lr"] = lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / steps)))
            idx = rng.integers(0, n, batch_size)
            x = _to_tensor(train["images"][idx], device)
            y = torch.from_numpy(train["classes"][idx].astype(np.int64)).to(device)
            x, y = _augment(x, y, gen)
            loss = F.cross_entropy(net(x), y, weight=weight_t)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if bar is not None:
                bar.update(1)
                if step % 10 == 0:
                    bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
    finally:
        if bar is not None:
            bar.close()
    seconds = time.time() - t0
    metrics = {"steps": steps, "batch_size": batch_size, "lr": lr, "seed": seed, "seconds": seconds,
               "loss_first": losses[0], "loss_last50": float(np.mean(losses[-50:])),
               "class_weights": {c: float(v) for c, v in zip(CLASS_NAMES, weight)},
               "class_frequency": {c: float(v) for c, v in zip(CLASS_NAMES, freq)},
               "train_frames": n, "data": os.fspath(data_dir.resolve()), **info,
               "val": _evaluate(net, val, device) if len(val["images"]) else None}
    net.eval()
    save_segmenter(net, out_path, {"training": metrics, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    return metrics
