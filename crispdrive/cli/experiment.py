"""`crispdrive experiment TABLE|all`: the paper's tables at a chosen budget (crispdrive/experiments)."""

from __future__ import annotations

import shlex
import shutil
import sys
from pathlib import Path


def cmd_experiment(args) -> int:
    from ..eval.bench import parse_seeds
    from ..experiments.config import get_preset
    from ..experiments.runner import Workspace, plan, plan_markdown, run_table
    from ..experiments.tables import TABLES, get_table
    from ..policy.config import PolicyConfig
    from ..policy.config import get_preset as policy_preset_of
    from ..world_model.config import WorldModelConfig
    from ..world_model.config import get_preset as wm_preset_of
    from ..utils.overrides import parse_overrides

    tables = list(TABLES.values()) if args.table == "all" else [get_table(t) for t in args.table.split(",")]
    cfg = get_preset(args.preset)
    # wm.KEY / policy.KEY entries typed by the world-model / policy config (the presets the set names)
    sections = {"wm": WorldModelConfig, "policy": PolicyConfig}
    over = parse_overrides(args.set, cfg, sections=sections)
    if args.seeds:
        over["seeds"] = tuple(parse_seeds(args.seeds, allow_training=True))  # the rows' training seeds
    if args.eval_seeds:
        over["eval_seeds"] = tuple(parse_seeds(args.eval_seeds, "--eval-seeds", override_flag=None))
    if args.workers is not None:
        over["workers"] = args.workers
    wm_over = parse_overrides(args.set_wm, wm_preset_of(over.get("wm_preset", cfg.wm_preset)), flag="--set-wm")
    pol_over = parse_overrides(args.set_policy, policy_preset_of(over.get("policy_preset", cfg.policy_preset)),
                               flag="--set-policy")
    if wm_over:  # over --set wm.KEY=... entries, which are over the preset's own
        over["wm"] = {**over.get("wm", cfg.wm), **wm_over}
    if pol_over:
        over["policy"] = {**over.get("policy", cfg.policy), **pol_over}
    cfg = cfg.override(**over)
    rows = [r.strip() for r in args.rows.split(";")] if args.rows else None
    if rows and len(tables) != 1:
        raise ValueError("--rows names rows of one table; give one TABLE with it")
    if args.plan:
        p = plan(args.out, cfg, tables, rows)
        print(plan_markdown(p))
        return 0
    ws = Workspace(args.out, cfg, device=args.device, progress=not args.quiet, data=args.data,
                   vae_from=args.vae_from)
    command = "crispdrive " + " ".join(shlex.quote(a) for a in (args.argv or sys.argv[1:]))
    for t in tables:
        doc = run_table(ws, t, rows, command=command, scale=args.preset)
        md = Path(args.out) / f"{t.key}.md"
        print("\n" + md.read_text())
        if args.results:
            dest = Path(args.results)
            dest.mkdir(parents=True, exist_ok=True)
            for suffix in (".json", ".md"):
                shutil.copy2(Path(args.out) / f"{t.key}{suffix}", dest / f"{t.key}{suffix}")
            print(f"copied {t.key}.json/.md to {dest}")
        if not doc["complete"]:
            print(f"{t.key}: {len(doc['rows'])} of {len(t.rows)} rows measured")
    return 0


def register(sub) -> None:
    e = sub.add_parser("experiment", help="reproduce a table of the paper (3-10, or all) at a chosen budget",
                       description="Train, evaluate and tabulate the rows of the paper's tables. Every stage "
                                   "resumes; rows shared between tables are trained once per --out.")
    e.add_argument("table", help="table3 .. table10, a comma-separated list, or all")
    e.add_argument("--out", required=True, help="experiment directory (shared by the tables run into it)")
    e.add_argument("--preset", default="demo", help="debug | demo | bench | paper (the shared budget)")
    e.add_argument("--data", default=None, help="an existing expert dataset to train on (default: collect one)")
    e.add_argument("--vae-from", default=None,
                   help="reuse a pretrained camera VAE: a directory with vae.safetensors (RUN/world_model/vae)")
    e.add_argument("--seeds", default=None, help="training seeds, e.g. 0,1,2 (default: the preset's)")
    e.add_argument("--eval-seeds", default=None, help="crisp-bench evaluation seeds (default: the preset's)")
    e.add_argument("--rows", default=None, help="only these rows (names separated by ';')")
    e.add_argument("--workers", type=int, default=None, help="parallel evaluation / GRPO workers")
    e.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    e.add_argument("--set", action="append", metavar="KEY=VALUE", help="experiment config override (repeatable)")
    e.add_argument("--set-wm", action="append", metavar="KEY=VALUE", help="world-model override for every row")
    e.add_argument("--set-policy", action="append", metavar="KEY=VALUE", help="policy override for every row")
    e.add_argument("--results", default=None, help="also copy TABLE.json / TABLE.md here (e.g. docs/results)")
    e.add_argument("--plan", action="store_true",
                   help="only print what the tables would train and evaluate into --out (nothing is run or written)")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(fn=cmd_experiment, argv=None)


__all__ = ["register", "cmd_experiment"]
