"""The paper's experiment tables as data: each row is a set of switches on the world model and the policy, run under
the experiment's shared budget (config.py), and each column a metric the runner measures (runner.py).

Rows with the same switches are the same run: tables share them (the full Crisp-Drive row of Table 3 is the `(g)`
row of Table 4, the gated cross-attention row of Table 5, the Full GRPO row of Table 6, ...), so running every table
into one directory trains each distinct world model and policy once. The paper's numbers sit beside each row.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# column key -> (header, higher is better)
COLUMNS: dict[str, tuple[str, bool]] = {
    "DS": ("DS", True), "SR": ("SR %", True), "DE": ("DE", True), "Comf": ("Comf. %", True),
    "Diversity": ("Diversity", True), "Lat_step_ms": ("Lat. ms/step", False), "Lat_imag_step_ms": ("Lat. ms/imagined step", False),
    "Lat_imag_ms": ("Latency ms", False),
    **{f"FID_{h}s": (f"FID {h}s", False) for h in (1, 3, 5, 10)},
    **{f"FVD_{h}s": (f"FVD {h}s", False) for h in (1, 3, 5, 10)},
    "NTA_IoU": ("NTA-IoU", True), "NTL_IoU": ("NTL-IoU", True),
    "Success": ("Success %", True), "Coll": ("Coll. %", False), "Dist": ("Min. clearance m", True),
    "Jerk": ("Jerk m/s³", False),
    **{a: (h, True) for a, h in (("merging", "Merging"), ("overtaking", "Overtaking"),
                                 ("emergency_brake", "Emergency Brake"), ("give_way", "Give Way"),
                                 ("traffic_sign", "Traffic Sign"), ("mean", "Mean"))},
}
OPENLOOP_COLUMNS = {c for c in COLUMNS if c.startswith(("FID", "FVD", "NT"))}
SAFETY_COLUMNS = ("Success", "Coll", "Dist", "Jerk")  # per style: eval/diversity.per_style_table
ABILITY_COLUMNS = ("merging", "overtaking", "emergency_brake", "give_way", "traffic_sign", "mean")
CLOSED_LOOP_COLUMNS = {"DS", "SR", "DE", "Comf", "Diversity", *ABILITY_COLUMNS}  # read from a row's evaluation


@dataclass(frozen=True)
class Row:
    name: str
    wm: dict = field(default_factory=dict)  # world-model switches (WorldModelConfig fields)
    policy: dict = field(default_factory=dict)  # policy switches (PolicyConfig fields)
    grpo: bool = True  # False: the PPO policy is evaluated (no GRPO stage)
    style: str | None = None  # Table 8: the row reads one style's per-ability scores
    closed_loop: bool = True  # False: open-loop metrics only (the paper's DreamerV3 row of Table 7)
    paper: dict = field(default_factory=dict)  # column -> the paper's number


@dataclass(frozen=True)
class Table:
    key: str
    paper_label: str
    title: str
    columns: tuple[str, ...]
    rows: tuple[Row, ...]
    notes: tuple[str, ...] = ()
    # the row the paper's claim is about ("ours"): every other closed-loop row gets a paired verdict against it
    # (runner.row_verdicts; docs/experiments.md "A claim's verdict")
    reference: str | None = None

    def row(self, name: str) -> Row:
        for r in self.rows:
            if r.name == name:
                return r
        raise ValueError(f"{self.key}: no row {name!r}; rows: {', '.join(r.name for r in self.rows)}")


def _p(cols, *vals) -> dict:
    return dict(zip(cols, vals))


NO_REL = {"relevance": "split"}  # two-branch state without the relevance process
NO_TEMP = {"temporal": "none"}
FULL = Row("Full Crisp-Drive")

_T3 = ("DS", "SR", "DE", "FID_10s", "FVD_10s", "Diversity")
_T4 = ("DS", "SR", "DE", "Comf")
_T5 = ("DS", "SR", "FID_10s", "FVD_10s", "Lat_imag_step_ms")
_T6 = ("DS", "SR", "Comf", "Diversity")
_T7 = ("DS", "SR", "DE", "Comf", "FID_1s", "FVD_1s", "FID_3s", "FVD_3s", "FID_5s", "FVD_5s", "FID_10s", "FVD_10s",
       "NTA_IoU", "NTL_IoU")
_T9 = ("DS", "SR", "DE", "Lat_imag_ms")

TABLES: dict[str, Table] = {t.key: t for t in (
    Table("table3", "Table 3", "Ablation of the proposed components", _T3, (
        Row("Base WM + PPO", wm={"architecture": "single_branch"}, grpo=False,
            paper=_p(_T3, 65.23, 45.34, 135.34, 90.5, 696.8, 0.142)),
        Row("+ Temporal Consistency", wm=NO_REL, grpo=False, paper=_p(_T3, 73.10, 52.46, 156.82, 78.20, 558.60, 0.168)),
        Row("+ Relevance Process", wm=NO_TEMP, grpo=False, paper=_p(_T3, 75.42, 54.88, 168.47, 86.30, 632.50, 0.194)),
        Row("+ Multi-style GRPO", wm={**NO_TEMP, **NO_REL}, paper=_p(_T3, 78.63, 58.27, 177.95, 90.50, 696.80, 0.452)),
        Row("Full Crisp-Drive", paper=_p(_T3, 84.12, 63.21, 192.27, 69.4, 428.2, 0.524)),
    ), notes=("Every row's policy is style-conditioned and trained on sampled styles; 'Multi-style GRPO' x = the "
              "PPO policy is evaluated without the GRPO stage.",
              "'Relevance Process' x = the two-branch state without the relevance decomposition (relevance=split); "
              "Base WM = the single-branch RSSM of the same width (world_model/baselines.py)."),
       reference="Full Crisp-Drive"),
    Table("table4", "Table 4", "Ablation of relevance modelling", _T4, (
        Row("(a) None: full z_t", wm={"relevance": "undivided"}, paper=_p(_T4, 54.23, 44.25, 84.17, 16.42)),
        Row("(b) z_t -> (z_ego, z_env)", wm={"relevance": "split"}, paper=_p(_T4, 69.12, 51.53, 119.21, 19.01)),
        Row("(c) Attn", wm={"relevance": "attention"}, paper=_p(_T4, 73.24, 54.17, 139.86, 27.32)),
        Row("(d) Attn_rand", wm={"relevance_labels": "random"}, paper=_p(_T4, 67.48, 50.36, 123.75, 21.84)),
        Row("(e) Attn_d", wm={"relevance_labels": "dist"}, paper=_p(_T4, 79.16, 59.28, 175.64, 41.73)),
        Row("(f) Attn_TTC", wm={"relevance_labels": "ttc"}, paper=_p(_T4, 80.74, 60.51, 181.92, 44.36)),
        Row("(g) Attn_d+TTC (ours)", paper=_p(_T4, 84.12, 63.21, 192.27, 49.51)),
    ), reference="(g) Attn_d+TTC (ours)"),
    Table("table5", "Table 5", "Temporal modelling architectures (same history m and budget)", _T5, (
        Row("No history", wm={"temporal": "none"}, paper=_p(_T5, 70.11, 49.23, 81.50, 549.80, 12.40)),
        Row("Mean pooling", wm={"temporal": "mean"}, paper=_p(_T5, 74.36, 53.18, 78.62, 526.40, 12.73)),
        Row("GRU history", wm={"temporal": "gru"}, paper=_p(_T5, 77.82, 56.21, 75.48, 493.65, 13.58)),
        Row("Cross-attention w/o gate", wm={"temporal": "xattn"}, paper=_p(_T5, 81.05, 60.02, 72.31, 458.74, 14.26)),
        Row("Gated cross-attention (ours)", paper=_p(_T5, 84.12, 63.21, 69.40, 428.20, 14.61)),
    ), notes=("Lat. = median wall time of one imagined step (prior, the temporal module, relevance, e~, the "
              "policy's sample, reward, continuation, critic) at batch 1 on one CPU thread: where the temporal "
              "module runs. The camera-only agent's control step does not run it (its posterior update needs no "
              "refined prior), so that latency is the same for every row; the paper's column is on its GPU and "
              "does not say which step it times.",),
       reference="Gated cross-attention (ours)"),
    Table("table6", "Table 6", "Policy optimisation mechanisms (same PPO initialisation)", _T6, (
        Row("PPO", grpo=False, paper=_p(_T6, 65.07, 49.12, 20.55, 0.151)),
        Row("PPO-longer", policy={"variant": "ppo_longer"}, grpo=False, paper=_p(_T6, 67.84, 51.07, 24.63, 0.173)),
        Row("Trajectory-return PPO", policy={"variant": "trajectory_return"}, grpo=False,
            paper=_p(_T6, 73.26, 55.42, 34.17, 0.314)),
        Row("GRPO w/o KL", policy={"beta_kl": 0.0}, paper=_p(_T6, 80.48, 60.17, 45.82, 0.468)),
        Row("Full GRPO", paper=_p(_T6, 84.12, 63.21, 49.51, 0.524)),
    ), reference="Full GRPO"),
    Table("table7", "Table 7", "Temporal consistency regularisation: closed loop and open-loop imagined rollouts", _T7, (
        Row("DreamerV3-style (Base WM)", wm={"architecture": "single_branch"}, closed_loop=False,
            paper=_p(_T7, None, None, None, None, 45.8, 452.0, 72.3, 573.2, 90.5, 696.8, 145.1, 879.3, 0.102, 32.214)),
        Row("Iso-Dream++-style", wm={**NO_TEMP, **NO_REL},
            paper=_p(_T7, 44.54, 16.71, 170.21, 48.64, 29.7, 182.3, 45.1, 399.2, 59.3, 462.7, 91.7, 552.3, 0.115,
                     36.786)),
        Row("Ours w/o Temporal Reg.", wm=NO_TEMP,
            paper=_p(_T7, 70.11, 49.23, 142.13, 23.51, 17.2, 122.7, 37.6, 321.2, 67.9, 502.1, 81.5, 549.8, 0.231,
                     50.113)),
        Row("Ours with Temporal Reg.",
            paper=_p(_T7, 84.12, 63.21, 192.27, 49.51, 12.3, 99.3, 24.7, 257.3, 46.5, 372.5, 69.4, 428.2, 0.392,
                     55.122)),
    ), notes=("Iso-Dream++-style = our two-branch RSSM without the temporal and relevance modules (not the authors' "
              "code); DreamerV3-style = our single-branch RSSM (open loop only, as in the paper).",),
       reference="Ours with Temporal Reg."),
    Table("table8", "Table 8", "Style-conditioned multi-ability (same routes and seeds)", ABILITY_COLUMNS, (
        Row("C (conservative)", style="conservative", paper=_p(ABILITY_COLUMNS, 38.12, 45.00, 80.00, 65.00, 72.00, 60.02)),
        Row("M (moderate)", style="moderate", paper=_p(ABILITY_COLUMNS, 45.22, 65.00, 80.00, 65.00, 70.00, 65.04)),
        Row("A (aggressive)", style="aggressive", paper=_p(ABILITY_COLUMNS, 50.80, 75.00, 70.00, 45.00, 65.00, 61.16)),
    )),
    Table("table10", "Table 10", "Per-style safety: the analog of the paper's real-world table", SAFETY_COLUMNS, (
        Row("C (conservative)", style="conservative", paper=_p(SAFETY_COLUMNS, 93.33, 1.67, 1.41, 0.543)),
        Row("M (moderate)", style="moderate", paper=_p(SAFETY_COLUMNS, 95.00, 1.67, 1.18, 0.667)),
        Row("A (aggressive)", style="aggressive", paper=_p(SAFETY_COLUMNS, 88.33, 8.33, 0.94, 0.817)),
    ), notes=("Ours: every crisp-bench route of the experiment per style — success as Bench2Drive counts it, routes "
              "with any collision, mean over routes of the minimum centre distance to another road user, mean "
              "absolute longitudinal jerk. The paper's: 60 real-world trials per style (Dynamic, Static, Turning "
              "pooled; clearance and jerk averaged over the three) on an AGV — a different vehicle, scale and "
              "clearance definition.",)),
    Table("table9", "Table 9", "Imagination horizon tau", _T9, (
        Row("tau = 3", policy={"horizon": 3}, paper=_p(_T9, 77.12, 60.17, 172.11, 115)),
        Row("tau = 6", paper=_p(_T9, 84.12, 63.21, 192.27, 231)),
        Row("tau = 9", policy={"horizon": 9}, paper=_p(_T9, 88.43, 66.33, 201.77, 473)),
        Row("tau = 12", policy={"horizon": 12}, paper=_p(_T9, 86.23, 65.57, 199.34, 723)),
    ), notes=("Latency = median wall time of imagining one PPO batch of tau-step rollouts (the experiment's PPO "
              "batch) on this machine; the paper does not say what its latency measures.",), reference="tau = 6"),
)}


def get_table(key: str) -> Table:
    k = key.lower().replace(" ", "").replace("_", "")
    if k.isdigit():
        k = f"table{k}"
    try:
        return TABLES[k]
    except KeyError:
        raise ValueError(f"unknown table {key!r}; known: {', '.join(TABLES)} (or 'all')") from None
