"""Benchmark of the shared camera VAE on this machine's CPU (or a GPU with --device cuda).

Prints

  * training throughput, images/s of forward + backward + Adam step, at 64x64 and 32x32, batch = 6 cameras x 16;
  * encode throughput (posterior only, inference mode), images/s and dataset steps/s (6 cameras per step);
  * end to end (unless --no-e2e): ``pretrain_vae`` steps on a small synthetic dataset (frame sampling included), and
    ``build_latent_cache`` on it (decompress + encode + write), with the cache's size on disk per step.

Usage:  .venv/bin/python benchmarks/bench_vae.py [--base-ch 32] [--repeats 5] [--device cpu] [--no-e2e]
                                                [--sizes 64,32] [--batch 96] [--encode-batch 256] [--json F]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench_data, also when this file is loaded by path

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


def bench_e2e(size: int, base_ch: int, device: str, episodes: int, steps_per_ep: int, train_steps: int,
              batch: int = N_CAM * 16) -> dict:
    from bench_data import render_cameras  # benchmarks/bench_data.py: simulator-like frames (realistic sizes)

    from crispdrive.data.format import synthetic_episode, write_episode
    from crispdrive.world_model.latent_cache import build_latent_cache
    from crispdrive.world_model.vae_train import pretrain_vae

    tmp = Path(tempfile.mkdtemp(prefix="bench-vae-"))
    try:
        data = tmp / "data"
        for e in range(episodes):
            ep = synthetic_episode(steps_per_ep, n_cam=N_CAM, hw=(size, size), seed=e)
            ep.steps["images"] = render_cameras(steps_per_ep, N_CAM, size, size, seed=e)
            write_episode(data, ep)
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
        return {"size": size, "pretrain_images_per_s": m["images_per_s"], "losses": [m["losses"][0], m["losses"][-1]],
                "cache_steps_per_s": n_steps / dt, "source_kib_per_step": src_bytes / n_steps / 1024,
                "cache_kib_per_step": lat_bytes / n_steps / 1024}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base-ch", type=int, nargs="+", default=[32])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-e2e", action="store_true")
    ap.add_argument("--e2e-episodes", type=int, default=2)
    ap.add_argument("--e2e-steps", type=int, default=100, help="steps per synthetic episode")
    ap.add_argument("--e2e-train-steps", type=int, default=6)
    ap.add_argument("--sizes", default="64,32", help="image sizes, comma-separated (multiples of 8)")
    ap.add_argument("--batch", type=int, default=N_CAM * 16, help="training batch in images (6 cameras x 16)")
    ap.add_argument("--encode-batch", type=int, default=256, help="images per encode call")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    try:
        sizes = [int(x) for x in args.sizes.split(",") if x]
    except ValueError:
        sizes = []
    if not sizes or any(x < 8 or x % 8 for x in sizes):
        ap.error(f"--sizes {args.sizes!r} must be comma-separated image sizes, multiples of 8")
    for flag, v in (("--repeats", args.repeats), ("--batch", args.batch), ("--encode-batch", args.encode_batch),
                    ("--e2e-episodes", args.e2e_episodes), ("--e2e-steps", args.e2e_steps),
                    ("--e2e-train-steps", args.e2e_train_steps), *(("--base-ch", b) for b in args.base_ch)):
        if v < 1:
            ap.error(f"{flag} {v} must be >= 1")
    print(f"torch {torch.__version__}, device {args.device}, threads {torch.get_num_threads()}")
    batch = args.batch
    out: dict = {"device": args.device, "threads": torch.get_num_threads(), "batch": batch, "runs": []}
    for base_ch in args.base_ch:
        n_params = sum(p.numel() for p in ImageVAE(base_ch=base_ch).parameters())
        print(f"ImageVAE base_ch={base_ch} latent_ch=8 n_down=3 ({n_params / 1e6:.2f} M parameters)")
        run = {"base_ch": base_ch, "params_M": n_params / 1e6, "sizes": [], "e2e": []}
        for size in sizes:
            tr = bench_train(size, base_ch, batch, args.repeats, args.device)
            en = bench_encode(size, base_ch, args.encode_batch, args.repeats, args.device)
            run["sizes"].append({"size": size, "train_images_per_s": tr, "encode_images_per_s": en})
            print(f"  {size}x{size}: train {tr:7.0f} images/s (batch {batch}, {batch / tr:.2f} s/step)   "
                  f"encode {en:7.0f} images/s = {en / N_CAM:6.0f} steps/s of {N_CAM} cameras")
        if not args.no_e2e:
            for size in sizes:
                run["e2e"].append(bench_e2e(size, base_ch, args.device, args.e2e_episodes, args.e2e_steps,
                                            args.e2e_train_steps, batch))
        out["runs"].append(run)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
