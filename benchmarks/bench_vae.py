"""Benchmark of the shared camera VAE on this machine's CPU (or a GPU with --device cuda).

Prints

  * training throughput, images/s of forward + backward + Adam step, at 64x64 and 32x32, batch = 6 cameras x 16;
  * encode throughput (posterior only, inference mode), images/s and dataset steps/s (6 cameras per step);
  * end to end (unless --no-e2e): ``pretrain_vae`` steps on a small synthetic dataset (frame sampling included), and
    ``build_latent_cache`` on it (decompress + encode + write), with the cache's size on disk per step.

Usage:  .venv/bin/python benchmarks/bench_vae.py [--base-ch 32] [--repeats 5] [--device cpu] [--no-e2e]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.world_model.vae import ImageVAE, vae_loss  # noqa: E402

N_CAM = 6


def _median_time(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def bench_train(size: int, base_ch: int, batch: int, repeats: int, device: str) -> float:
    torch.manual_seed(0)
    model = ImageVAE(image_size=size, base_ch=base_ch).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.rand(batch, 3, size, size, device=device)
    gen = torch.Generator(device=device).manual_seed(0)

    def step():
        loss = vae_loss(x, model(x, generator=gen), 1e-3)
        opt.zero_grad(set_to_none=True)
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if device != "cpu":
            torch.cuda.synchronize()

    return batch / _median_time(step, repeats)


def bench_encode(size: int, base_ch: int, batch: int, repeats: int, device: str) -> float:
    torch.manual_seed(0)
    model = ImageVAE(image_size=size, base_ch=base_ch).to(device).eval()
    x = torch.rand(batch, 3, size, size, device=device)

    @torch.inference_mode()
    def enc():
        model.encode(x)
        if device != "cpu":
            torch.cuda.synchronize()

    return batch / _median_time(enc, repeats)


def bench_e2e(size: int, base_ch: int, device: str, episodes: int, steps_per_ep: int, train_steps: int) -> None:
    from bench_data import render_cameras  # benchmarks/bench_data.py: simulator-like frames (realistic sizes)

    from crispdrive.data.format import synthetic_episode, write_episode
    from crispdrive.world_model.latent_cache import build_latent_cache
    from crispdrive.world_model.vae import pretrain_vae

    tmp = Path(tempfile.mkdtemp(prefix="bench-vae-"))
    try:
        data = tmp / "data"
        for e in range(episodes):
            ep = synthetic_episode(steps_per_ep, n_cam=N_CAM, hw=(size, size), seed=e)
            ep.steps["images"] = render_cameras(steps_per_ep, N_CAM, size, size, seed=e)
            write_episode(data, ep)
        batch = N_CAM * 16
        vae = tmp / "vae" / "vae.safetensors"
        m = pretrain_vae(data, vae, steps=train_steps, batch_size=batch, image_size=size, base_ch=base_ch,
                         device=device, progress=False, resume=False, checkpoint_every=train_steps, strip_frames=0)
        print(f"  pretrain_vae {size}x{size}: {m['images_per_s']:7.0f} images/s end to end "
              f"({train_steps} steps of {batch}, sampling + checkpoint included; loss {m['losses'][0]:.4f} -> "
              f"{m['losses'][-1]:.4f})")
        t = time.perf_counter()
        out = build_latent_cache(data, vae, tmp / "lat", device=device, progress=False)
        dt = time.perf_counter() - t
        n_steps = episodes * steps_per_ep
        src_bytes = sum(p.stat().st_size for p in data.glob("ep-*.zip"))
        lat_bytes = sum(p.stat().st_size for p in out.glob("ep-*.zip"))
        print(f"  build_latent_cache {size}x{size}: {n_steps / dt:7.0f} steps/s ({n_steps * N_CAM / dt:.0f} "
              f"images/s; {n_steps} steps in {dt:.1f} s); on disk {src_bytes / n_steps / 1024:.1f} KiB/step with "
              f"images -> {lat_bytes / n_steps / 1024:.1f} KiB/step cached")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base-ch", type=int, nargs="+", default=[32])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-e2e", action="store_true")
    ap.add_argument("--e2e-episodes", type=int, default=2)
    ap.add_argument("--e2e-steps", type=int, default=100, help="steps per synthetic episode")
    ap.add_argument("--e2e-train-steps", type=int, default=6)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, device {args.device}, threads {torch.get_num_threads()}")
    batch = N_CAM * 16
    for base_ch in args.base_ch:
        n_params = sum(p.numel() for p in ImageVAE(base_ch=base_ch).parameters())
        print(f"ImageVAE base_ch={base_ch} latent_ch=8 n_down=3 ({n_params / 1e6:.2f} M parameters)")
        for size in (64, 32):
            tr = bench_train(size, base_ch, batch, args.repeats, args.device)
            en = bench_encode(size, base_ch, 256, args.repeats, args.device)
            print(f"  {size}x{size}: train {tr:7.0f} images/s (batch {N_CAM}x16, {batch / tr:.2f} s/step)   "
                  f"encode {en:7.0f} images/s = {en / N_CAM:6.0f} steps/s of {N_CAM} cameras")
        if not args.no_e2e:
            for size in (64, 32):
                bench_e2e(size, base_ch, args.device, args.e2e_episodes, args.e2e_steps, args.e2e_train_steps)


if __name__ == "__main__":
    main()
