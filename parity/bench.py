"""`parity bench`: both twins' benchmarks in one process tree, side by side, with the goal ratios.

    parity bench --config NAME --batch B --steps N [--data DIR | --synthetic N] [--set k=v ...]
                 [--twins jax,torch] [--llm config|both] [--baseline NAME] [--json [FILE]]

Each twin runs as a child process, `python -m pmjax.cli bench ...` then `python -m pmtorch.cli
bench ...` with the same flags, one after the other and never both at once (they would contend for
the cores); each writes its JSON report (pmbench.report.BENCH_KEYS and more) to a temporary file
read back here. `--synthetic N`: the scenes are written and preprocessed once, here, and both
children read that folder (`--data`), so both twins time the same scenes.

`--llm both` also runs the RealMotion counterpart (`counterpart`) right after each twin's own run
and reports PanguMotion / RealMotion inference latency per twin (goal <= GOAL_LATENCY_RATIO):
the model's child also builds the counterpart and times both batch-1 clips alternately
(`--latency-baseline`, the report's `paired_latency`), and that ratio is the goal's (the ratio
of the two separate runs, minutes apart on a machine whose speed drifts, is kept as
`latency_ratio_separate`).

Ratios (`twin_ratios`, constants in pmbench.goals): per twin,
    train_over_upstream = train_samples_per_s / torch fp32 matmul GFLOP/s / U,
        U = UPSTREAM_TRAIN_PER_MATMUL = 2.29 / 201 (ANCHORS.md). The matmul is torch's fp32
        2048^3 matmul measured around that twin's own run: a short probe process right before
        and right after it (`torch_matmul_probes`), their mean the twin's denominator
        (`torch_matmul_by_twin`), because this VM's matmul reading drifts by tens of percent
        within minutes and the twins run minutes apart. Without probes (they failed) the torch
        child's `matmul_gflops_per_s`, or one measured here after the children
        (`torch_matmul_source` says which);
    llm_over_matmul = llm_gflops_per_s / the same report's fp32 matmul_gflops_per_s, and
    llm_over_matmul_dtype against the matmul of the LLM compute dtype (the goal's reading);
    loader_over_train = loader_samples_per_s / train_samples_per_s.
The 1-minute load average is recorded here at the start and the end, and by each child.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pmbench import batches as bb, goals as gl, report as rp
from pmbench.cpu import cpu_info, describe

__all__ = ["TWINS", "BenchError", "child_argv", "run_twin", "counterpart",
           "twin_ratios", "cpu_notes", "torch_matmul_probe", "matmul_denominators",
           "run_parity_bench", "format_report", "main_bench"]

TWINS = ("jax", "torch")
PROBE_SOURCE = "torch probes before and after each twin's run (their mean per twin)"
_MODULES = {"jax": "pmjax.cli", "torch": "pmtorch.cli"}
# Paper presets whose RealMotion counterpart is a preset (the "_i" ones are single-frame).
_PAPER_PREFIXES = ("pangumotion", "llamamotion")


class BenchError(RuntimeError):
    """A twin's bench failed (the message names the command and ends with its stderr)."""


def _twins(text: str) -> list[str]:
    twins = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in twins if t not in TWINS]
    if bad or not twins:
        raise ValueError(f"--twins {text!r}: expected a comma separated list of {', '.join(TWINS)}")
    return twins


def child_argv(twin: str, config: str, sets, batch: int, steps: int, data, quick: bool,
               json_path, latency_baseline: tuple[str, list[str]] | None = None) -> list[str]:
    """The command line of one twin's bench (`python -m pmjax.cli bench ...`);
    latency_baseline (config, sets): its --latency-baseline flags."""
    argv = [sys.executable, "-m", _MODULES[twin], "bench", "--config", str(config),
            "--batch", str(batch), "--steps", str(steps), "--json", str(json_path)]
    for s in sets:
        argv += ["--set", s]
    if latency_baseline is not None:
        argv += ["--latency-baseline", str(latency_baseline[0])]
        for s in latency_baseline[1]:
            argv += ["--latency-baseline-set", s]
    if data:
        argv += ["--data", str(data)]
    if quick:
        argv.append("--quick")
    return argv


def run_twin(argv: list[str], json_path, timeout: float | None = None) -> dict:
    """Runs one child bench to completion and returns its JSON report (raises BenchError)."""
    t0 = time.perf_counter()
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise BenchError(f"{' '.join(argv[2:])}: no result after {timeout:g} s") from None
    if p.returncode != 0 or not Path(json_path).is_file():
        raise BenchError(f"{' '.join(argv[2:])}: exit status {p.returncode}; stderr:\n"
                         f"{p.stderr[-3000:]}")
    report = json.loads(Path(json_path).read_text())
    report["process_wall_s"] = time.perf_counter() - t0
    return report


def counterpart(cfg, baseline: str | None = None) -> tuple[str, list[str]]:
    """(config, extra --set) of the RealMotion run that `--llm both` compares against.

    `baseline` if given; for a paper preset (pangumotion*, llamamotion) the paper's RealMotion
    preset (realmotion_i for the single-frame "_i" ones); otherwise the same config with
    llm.kind = none (the same encoder and decoder without the LLM block)."""
    if baseline:
        return baseline, []
    name = cfg.name
    preset = (Path(__file__).resolve().parents[1] / "configs" / f"{name}.toml").is_file()
    if preset and name.startswith(_PAPER_PREFIXES):
        return ("realmotion_i" if name.endswith("_i") else "realmotion"), []
    return None, ["llm.kind=none"]


def _ratio(a, b):
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b:
        return a / b
    return None


LATENCY_SEPARATE = "separate processes: the model's infer_ms_p50 / its counterpart run's"
LATENCY_PAIRED = ("paired in the model's process: median of {n} per-pair ratios, the two clips "
                  "timed alternately (paired_latency)")


def twin_ratios(twin: str, r: dict, torch_matmul: float | None, base: dict | None = None) -> dict:
    """The goal ratios of one twin's report `r` (see the module doc); `base`: its RealMotion run."""
    dtype = r.get("compute_dtype", "float32")
    mm_dtype = r.get("matmul_bf16_gflops_per_s") if dtype == "bfloat16" else r.get("matmul_gflops_per_s")
    per_mm = _ratio(r.get("train_samples_per_s"), torch_matmul)
    out = {
        "train_per_torch_matmul": per_mm,
        "train_over_upstream": _ratio(per_mm, gl.UPSTREAM_TRAIN_PER_MATMUL),
        "train_goal": gl.GOAL_TRAIN_OVER_UPSTREAM.get((twin, dtype)),
        "llm_over_matmul": _ratio(r.get("llm_gflops_per_s"), r.get("matmul_gflops_per_s")),
        "llm_over_matmul_dtype": _ratio(r.get("llm_gflops_per_s"), mm_dtype),
        "llm_goal": gl.GOAL_LLM_OVER_MATMUL,
        "loader_over_train": _ratio(r.get("loader_samples_per_s"), r.get("train_samples_per_s")),
        "loader_goal": gl.GOAL_LOADER_OVER_TRAIN,
    }
    paired = r.get("paired_latency")
    if base is not None:
        out.update(latency_ratio=_ratio(r.get("infer_ms_p50"), base.get("infer_ms_p50")),
                   stream_latency_ratio=_ratio(r.get("stream_step_ms_p50"),
                                               base.get("stream_step_ms_p50")),
                   latency_goal=gl.GOAL_LATENCY_RATIO, latency_source=LATENCY_SEPARATE)
    if paired:   # timed interleaved in the model's own process: preferred
        out.update(latency_ratio_separate=out.get("latency_ratio"),
                   stream_latency_ratio_separate=out.get("stream_latency_ratio"),
                   latency_ratio=paired.get("latency_ratio_p50"),
                   stream_latency_ratio=paired.get("stream_latency_ratio_p50"),
                   latency_goal=gl.GOAL_LATENCY_RATIO,
                   latency_source=LATENCY_PAIRED.format(n=paired.get("pairs")))
    return out


def cpu_notes(info: dict, compute_dtype: str | None) -> list[str]:
    """What this CPU means for reading the goals: the anchors' CPU class, native bfloat16."""
    notes = []
    if info.get("anchor_class") is False:
        notes.append(f"cpu: {describe(info)} is not the anchors' CPU class (ANCHORS.md: "
                     "Sapphire Rapids, AVX-512 with AMX); train_over_upstream divides by this "
                     "CPU's own torch fp32 matmul, so it compares how near each twin runs to "
                     "this CPU's matmul with how near upstream ran to that CPU's, not speeds; "
                     "to read the train goals here, time upstream beside the twins on this CPU "
                     "(docs/PERFORMANCE.md, \"Upstream measured on this machine\")")
    if compute_dtype == "bfloat16" and info.get("native_bf16") is False:
        notes.append("cpu: no native bfloat16 (neither AVX-512 BF16 nor AMX): torch emulates "
                     "bfloat16 products and XLA converts them, so the bfloat16 goals cannot be "
                     "judged on this CPU")
    return notes


def _torch_matmul_here(n: int) -> float:
    from pmtorch.bench import matmul_gflops, set_threads

    set_threads()
    return matmul_gflops(n)


def torch_matmul_probe(n: int, timeout: float = 120.0) -> float | None:
    """torch's fp32 n^3 matmul GFLOP/s in a fresh child process (every core, as the benches),
    or None when the probe fails."""
    code = f"from parity.bench import _torch_matmul_here; print(_torch_matmul_here({int(n)}))"
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=timeout)
        return float(p.stdout.strip().splitlines()[-1]) if p.returncode == 0 else None
    except (subprocess.TimeoutExpired, ValueError, IndexError):
        return None


def matmul_denominators(reports: dict, probes: dict, fallback) -> dict:
    """{twin: (torch fp32 matmul GFLOP/s, source)}: the mean of the probes around the twin's
    run when there are any, else `fallback()` -> (value, source), called at most once."""
    out, fb = {}, []
    for twin in reports:
        vals = [v for v in probes.get(twin, []) if isinstance(v, (int, float)) and v > 0]
        if vals:
            out[twin] = (sum(vals) / len(vals), PROBE_SOURCE)
        else:
            fb = fb or [fallback()]
            out[twin] = fb[0]
    return out


def _fallback_matmul(reports: dict, quick: bool) -> tuple:
    """(GFLOP/s, source) without probes: the torch child's reading, else one measured here."""
    t = reports.get("torch")
    if t is not None:
        return t.get("matmul_gflops_per_s"), "torch child (same run)"
    n = next(iter(reports.values())).get("matmul_n", 512 if quick else 2048)
    return _torch_matmul_here(int(n)), f"parity bench process after the children ({n}^3)"


def _prepare_synthetic(cfgs, num: int, root: Path) -> dict:
    """{repr(data config): preprocessed folder} of `num` synthetic scenes, once per data config."""
    out = {}
    for cfg in cfgs:
        key = repr(cfg.data)
        if key not in out:
            folder = root / f"d{len(out)}"
            bb.synthetic_dataset(cfg, num, out_dir=folder)       # writes folder/raw, folder/npz
            out[key] = str(folder / "npz")
    return out


def run_parity_bench(config: str, sets=(), batch: int = 8, steps: int = 8, data=None,
                     synthetic: int = 0, twins=TWINS, llm: str = "config",
                     baseline: str | None = None, quick: bool = False,
                     timeout: float | None = None, log=sys.stderr) -> dict:
    """Runs the twins' benches one after the other and returns the merged report (JSON-able).

    {"twins": {twin: report}, "baseline": {"config", "set", "twins": {twin: report}} (llm both),
    "ratios": {key: jax / torch} (both twins), "goals": {twin: twin_ratios}, "errors": {run: msg},
    "torch_matmul_gflops_per_s", "torch_matmul_source", "loadavg_1m_start", "loadavg_1m_end", ...}
    """
    from pmcore.config import load_config

    load0, t_start = os.getloadavg()[0], time.time()
    sets = list(sets)
    cfg = load_config(config, sets)
    runs = [("model", config, sets)]
    if llm == "both":
        if not cfg.llm.enabled:
            raise ValueError(f"--llm both: config {config!r} has no LLM block (llm.kind = none)")
        b_cfg, b_sets = counterpart(cfg, baseline)
        shared = [s for s in sets if not s.strip().startswith("llm.")]  # data, model, train
        runs.append(("baseline", b_cfg or config, shared + b_sets))
    paired = (runs[1][1], runs[1][2]) if llm == "both" else None
    merged = {"config": str(config), "set": sets, "batch": batch, "steps": steps,
              "source": data or (f"synthetic:{synthetic}" if synthetic else "anchor"),
              "quick": quick, "twins": {}, "errors": {}}
    probes: dict[str, list] = {}                              # twin: [before, after]
    mm_n = 512 if quick else 2048
    with tempfile.TemporaryDirectory(prefix="pm_parity_bench_") as tmp:
        folders = {}
        if synthetic and not data:
            folders = _prepare_synthetic([load_config(c, s) for _, c, s in runs], synthetic,
                                         Path(tmp))
        for twin in twins:
            for kind, c, s in runs:
                path = Path(tmp) / f"{twin}_{kind}.json"
                d = folders.get(repr(load_config(c, s).data), data)
                argv = child_argv(twin, c, s, batch, steps, d, quick, path,
                                  paired if kind == "model" else None)
                print(f"parity bench: {twin} {kind} ({c}) ...", file=log, flush=True)
                if kind == "model":
                    probes[twin] = [torch_matmul_probe(mm_n)]
                try:
                    rep = run_twin(argv, path, timeout)
                except BenchError as e:
                    merged["errors"][f"{twin}/{kind}"] = str(e)
                    print(f"parity bench: error: {e}", file=log)
                    continue
                finally:
                    if kind == "model":
                        probes[twin].append(torch_matmul_probe(mm_n))
                target = merged["twins"] if kind == "model" else \
                    merged.setdefault("baseline", {"config": c, "set": s, "twins": {}})["twins"]
                target[twin] = rep
                print(f"parity bench: {twin} {kind} done in {rep['process_wall_s']:.1f} s",
                      file=log, flush=True)
    reports = merged["twins"]
    dens = matmul_denominators(reports, probes, lambda: _fallback_matmul(reports, quick))
    merged["torch_matmul_probes"] = probes
    merged["torch_matmul_by_twin"] = {tw: v for tw, (v, _) in dens.items()}
    vals = [v for v, _ in dens.values() if v]          # the headline: the twins' mean
    merged["torch_matmul_gflops_per_s"] = sum(vals) / len(vals) if vals else None
    merged["torch_matmul_source"] = "; ".join(sorted({src for _, src in dens.values()})) or "none"
    base = merged.get("baseline", {}).get("twins", {})
    merged["goals"] = {tw: twin_ratios(tw, r, dens[tw][0], base.get(tw) if llm == "both" else None)
                       for tw, r in reports.items()}
    if "jax" in reports and "torch" in reports:
        merged["ratios"] = {k: _ratio(reports["jax"].get(k), reports["torch"].get(k))
                            for k in rp.BENCH_KEYS}
    merged["upstream_train_per_matmul"] = gl.UPSTREAM_TRAIN_PER_MATMUL
    merged["cpu"] = cpu_info()
    merged["cpu_notes"] = cpu_notes(merged["cpu"],
                                    cfg.llm.compute_dtype if cfg.llm.enabled else None)
    merged.update(loadavg_1m_start=load0, loadavg_1m_end=os.getloadavg()[0],
                  started_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
                  wall_s=time.time() - t_start)
    return merged


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return "-" if v is None else str(v)
    return f"{v:.4g}" if isinstance(v, (int, float)) else str(v)


def _table(reports: dict, twins, ratio: bool) -> list[str]:
    head = f"{'key':26s}" + "".join(f"{t:>12s}" for t in twins) + (f"{'jax/torch':>12s}" if ratio else "")
    lines = [head]
    for k in rp.BENCH_KEYS:
        vals = [reports.get(t, {}).get(k) for t in twins]
        row = f"{k:26s}" + "".join(f"{_fmt(v):>12s}" for v in vals)
        if ratio:
            row += f"{_fmt(_ratio(reports['jax'].get(k), reports['torch'].get(k))):>12s}"
        lines.append(row)
    return lines


def format_report(m: dict) -> str:
    """The merged report as text: the twins' keys side by side, the counterpart, the goals."""
    twins = list(m["twins"])
    both = "jax" in m["twins"] and "torch" in m["twins"]
    lines = [f"parity bench: {m['config']} B={m['batch']} steps={m['steps']} {m['source']}; "
             f"load 1m {m['loadavg_1m_start']:.2f} -> {m['loadavg_1m_end']:.2f}; "
             f"{m['wall_s']:.0f} s"]
    if m.get("cpu"):
        lines.append(f"cpu: {describe(m['cpu'])}")
    lines += _table(m["twins"], twins, both)
    if m.get("baseline"):
        b = m["baseline"]
        bt = list(b["twins"])
        lines += ["", f"RealMotion counterpart: {b['config']} {' '.join(b['set'])}".rstrip()]
        lines += _table(b["twins"], bt, "jax" in bt and "torch" in bt)
    by = m.get("torch_matmul_by_twin") or {}
    per = ", ".join(f"{t} {_fmt(v)}" for t, v in by.items())
    lines += ["", f"goals (torch fp32 matmul {_fmt(m['torch_matmul_gflops_per_s'])} GFLOP/s"
                  + (f" [{per}]" if per else "") + f", {m['torch_matmul_source']}; "
                  f"U = {gl.UPSTREAM_TRAIN_PER_MATMUL:.4g})",
              f"{'ratio':26s}" + "".join(f"{t:>12s}" for t in m["goals"]) + f"{'goal':>12s}"]
    rows = [("train_over_upstream", "train_goal", ">="), ("llm_over_matmul", None, ""),
            ("llm_over_matmul_dtype", "llm_goal", ">="), ("loader_over_train", "loader_goal", ">="),
            ("latency_ratio", "latency_goal", "<="), ("stream_latency_ratio", None, ""),
            ("latency_ratio_separate", None, ""), ("stream_latency_ratio_separate", None, "")]
    for key, goal, op in rows:
        if not any(key in g for g in m["goals"].values()):
            continue
        goals = [_fmt(g.get(goal)) for g in m["goals"].values()] if goal else []  # twin order
        goals = goals[:1] if len(set(goals)) == 1 else goals
        gtxt = f"{op} " + "/".join(goals) if goals and set(goals) != {"-"} else ""
        lines.append(f"{key:26s}" + "".join(f"{_fmt(g.get(key)):>12s}" for g in m["goals"].values())
                     + f"{gtxt:>12s}")
    for t, g in m["goals"].items():
        if g.get("latency_source"):
            lines.append(f"latency_ratio ({t}): {g['latency_source']}")
    lines += m.get("cpu_notes", [])
    for run, err in m["errors"].items():
        lines.append(f"ERROR {run}: {err.splitlines()[0]}")
    return "\n".join(lines)


def main_bench(args) -> int:
    """`parity bench`: exit status 0, or 1 when a twin's bench failed (its stderr is printed)."""
    if getattr(args, "latency", False):
        from parity.latency import format_latency_table, run_latency

        merged = run_latency(args.config, args.set, args.steps, _twins(args.twins),
                             args.latency_baseline, args.latency_baseline_set,
                             getattr(args, "quick", False), args.timeout)
        print(format_latency_table(merged))
        rp.write_json_report(merged, args.json)
        return 1 if merged["errors"] else 0
    merged = run_parity_bench(args.config, args.set, args.batch, args.steps, args.data,
                              args.synthetic, _twins(args.twins), args.llm, args.baseline,
                              getattr(args, "quick", False), args.timeout)
    print(format_report(merged))
    rp.write_json_report(merged, args.json)
    for err in merged["errors"].values():
        print(err, file=sys.stderr)
    return 1 if merged["errors"] else 0
