r"""Evaluation report of DMWM / Dreamer training runs: ``report.md`` and PNG figures.

Usage::

    python -m torchrl_dmwm.evaluation.report RUN_DIR [RUN_DIR ...] --out DIR \
        [--episodes N] [--no-eval] [--horizons 10 30 50 100] [--force]

Each ``RUN_DIR`` is a training run directory (``config.yaml``, ``summary.json``,
``checkpoints/last.pt``); a directory that is not a run is searched recursively for runs, so a
Hydra sweep directory works as well. Unless ``--no-eval`` is given, every run with a checkpoint
is evaluated on ``N`` held-out episodes (:func:`~torchrl_dmwm.evaluation.evaluate_run`; cached
in ``RUN_DIR/evaluation.json``, so a second report is fast). ``--no-eval`` uses the cached
evaluations where they exist and ``summary.json`` alone elsewhere.

Runs are grouped by env (and observation type), algo, ``imagination_horizon`` and
``linn.depth``; seeds are aggregated (mean ± std over seeds). The report holds:

- every run (dir, algo, env, seed, final / best return, env steps, held-out return);
- return vs env steps and vs episodes (``summary.json``'s ``eval_history``), one curve per
  group: ``returns_vs_env_steps.png``, ``returns_vs_episodes.png``;
- logical consistency by imagination horizon in the format of the paper's Table 2 / Appendix
  I (rows algo, columns ``H``; mean ± std over the held-out episodes of all seeds) and
  ``consistency_by_horizon.png``;
- open-loop prediction error of observations and rewards by prediction step
  (``open_loop_error.png``);
- LINN's logic-law regularisers r1–r14 and the global-chain diagnostic on held-out posteriors;
- the Figure 3 heatmap (``logic_heatmap.png``, :meth:`LINN.interpret` on imagined rollouts);
- where runs differ only in ``imagination_horizon`` or ``linn.depth``: final return vs ``H``
  (``return_vs_imagination_horizon.png``) and vs ``α`` (``return_vs_linn_depth.png``).

Sweeps (the paper's ablations) with the example script and Hydra's multirun (``-m``); every
combination becomes one run directory (``multirun/<date-time>/<job>_<overrides>``, the script's
``hydra.sweep`` setting), run one after the other::

    # DMWM-AC against the Dreamer baseline, 3 seeds (Figures 4-5, Table 2)
    python examples/dreamer_dmwm.py -m env=cartpole-swingup seed=0,1,2 algo=dmwm_ac,dreamer
    # imagination horizon (Figure 8: return vs H)
    python examples/dreamer_dmwm.py -m seed=0,1,2 algo=dmwm_ac,dreamer imagination_horizon=15,30,50
    # logic inference depth over extended horizons (Figure 9: return vs alpha)
    python examples/dreamer_dmwm.py -m seed=0,1,2 algo=dmwm_ac linn.depth=10,30,50 \
        imagination_horizon=30,50
    # one report over all of them
    python -m torchrl_dmwm.evaluation.report multirun/*/* --out report/

Add ``--episodes 100`` for the paper's 100 test episodes (slow on a CPU: the default is 10).
``algo=dmwm_gd`` runs are evaluated with their planner (slower than an actor). Headless pixel
runs: the report sets ``MUJOCO_GL=egl`` where it is unset, which serves DeepMind Control;
MuJoCo's own renderer (MyoSuite pixels) reads the variable when the package is imported, before
the report can set it, so run those as ``MUJOCO_GL=egl python -m torchrl_dmwm.evaluation.report
...``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from torchrl_dmwm.evaluation.metrics import DEFAULT_HORIZONS
from torchrl_dmwm.evaluation.runs import (
    CHECKPOINT_FILE,
    evaluate_run,
    find_runs,
    load_run,
    run_fields,
)

__all__ = ["FIGURES", "build_report", "main"]

#: File names of the report's figures.
FIGURES = {
    "returns_env_steps": "returns_vs_env_steps.png",
    "returns_episodes": "returns_vs_episodes.png",
    "consistency": "consistency_by_horizon.png",
    "open_loop": "open_loop_error.png",
    "heatmap": "logic_heatmap.png",
    "sweep_horizon": "return_vs_imagination_horizon.png",
    "sweep_depth": "return_vs_linn_depth.png",
}
_GROUP_FIELDS = ("env", "obs", "algo", "imagination_horizon", "linn_depth")
_SWEEP_FIELDS = {"imagination_horizon": "H", "linn_depth": "α"}
_OPEN_LOOP_STEPS = (1, 5, 10, 25, 50, 100)


# ---------------------------------------------------------------------------- grouping
def _group_key(fields: dict) -> tuple:
    return tuple(fields[name] for name in _GROUP_FIELDS)


def _sort_key(value) -> tuple:
    return (value is None, str(type(value)), value if value is not None else 0)


def _panel(fields: dict) -> str:
    return f"{fields['env']} ({fields['obs']})" if fields.get("obs") else str(fields["env"])


def _varying(runs: Sequence[dict], names: Iterable[str]) -> list[str]:
    return [n for n in names if len({repr(r["fields"][n]) for r in runs}) > 1]


def _label(fields: dict, varying: Sequence[str]) -> str:
    extra = [f"{_SWEEP_FIELDS[n]}={fields[n]}" for n in varying if n in _SWEEP_FIELDS]
    return f"{fields['algo']}" + (f" ({', '.join(extra)})" if extra else "")


def _groups(runs: Sequence[dict]) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for run in runs:
        groups[_group_key(run["fields"])].append(run)
    return dict(sorted(groups.items(), key=lambda kv: tuple(_sort_key(v) for v in kv[0])))


def _flatten(config, prefix: str = "") -> dict:
    if not isinstance(config, dict):
        return {prefix: config}
    out = {}
    for key, value in config.items():
        out.update(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def _other_differences(runs: Sequence[dict]) -> list[str]:
    """Config keys (flattened) that differ across runs, except grouping, seed and bookkeeping.

    Bookkeeping: ``resume``, ``progress`` and every key naming a directory.
    """
    flat = [_flatten(r["config"]) for r in runs]
    ignored = {
        "algo",
        "env",
        "obs",
        "seed",
        "imagination_horizon",
        "linn.depth",
        "resume",
        "progress",
    }
    keys = sorted(set().union(*flat)) if flat else []
    return [
        k
        for k in keys
        if k not in ignored and len({repr(f.get(k)) for f in flat}) > 1 and "dir" not in k
    ]


# ---------------------------------------------------------------------------- statistics
def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and std of the values that are not ``None``; NaN std for fewer than two."""
    array = np.asarray([v for v in values if v is not None], dtype=float)
    if array.size == 0:
        return math.nan, math.nan
    return float(array.mean()), float(array.std()) if array.size > 1 else math.nan


def _fmt(mean: float, std: float | None = None, digits: int = 3) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    if std is None or math.isnan(std):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _return_curve(runs: Sequence[dict], xkey: str) -> dict | None:
    """Mean ± std over seeds of ``return_mean`` on the union of the runs' x values."""
    histories = []
    for run in runs:
        history = [e for e in run["summary"].get("eval_history", []) if xkey in e]
        if history:
            history = sorted(history, key=lambda e: e[xkey])
            histories.append(history)
    if not histories:
        return None
    grid = np.array(sorted({float(e[xkey]) for h in histories for e in h}))
    curves, stds = [], []
    for history in histories:
        x = np.array([float(e[xkey]) for e in history])
        y = np.array([float(e["return_mean"]) for e in history])
        s = np.array([float(e.get("return_std", 0.0)) for e in history])
        inside = (grid >= x.min()) & (grid <= x.max())
        curves.append(np.where(inside, np.interp(grid, x, y), np.nan))
        stds.append(np.where(inside, np.interp(grid, x, s), np.nan))
    curves = np.stack(curves)
    mean = np.nanmean(curves, 0)
    # one seed: the spread of its own eval episodes; several: the spread over the seeds that
    # reach the point (none where only one does)
    if len(curves) == 1:
        std = stds[0]
    else:
        std, several = np.full(grid.shape, np.nan), (~np.isnan(curves)).sum(0) >= 2
        std[several] = np.nanstd(curves[:, several], 0)
    return {"x": grid, "mean": mean, "std": std, "seeds": len(curves)}


def _consistency(runs: Sequence[dict]) -> dict[int, tuple[float, float, int, str]]:
    """``{H: (mean, std, n, source)}``: pooled held-out episodes, else summary values by seed."""
    pooled: dict[int, list[float]] = defaultdict(list)
    for run in runs:
        evaluation = run["evaluation"] or {}
        for h, entry in (evaluation.get("consistency_by_horizon") or {}).items():
            pooled[int(h)].extend(entry["per_episode"])
    if pooled:
        return {h: (*_mean_std(v), len(v), "episodes") for h, v in sorted(pooled.items())}
    by_seed: dict[int, list[float]] = defaultdict(list)
    for run in runs:
        for h, value in (run["summary"].get("consistency_by_horizon") or {}).items():
            by_seed[int(h)].append(float(value))
    return {h: (*_mean_std(v), len(v), "seeds") for h, v in sorted(by_seed.items())}


def _open_loop(runs: Sequence[dict]) -> dict | None:
    """Per-step error pooled over seeds: episode-weighted mean, std of the episode mixture."""
    entries = [
        r["evaluation"]["open_loop"] for r in runs if (r["evaluation"] or {}).get("open_loop")
    ]
    if not entries:
        return None
    horizon = min(len(e["obs_mse"]) for e in entries)
    out = {"horizon": horizon, "context": entries[0]["context"]}
    weights = np.array([float(e["episodes"]) for e in entries])[:, None]
    for name in ("obs_mse", "reward_mse"):
        means = np.array([e[name][:horizon] for e in entries], dtype=float)
        stds = np.array([e[f"{name}_std"][:horizon] for e in entries], dtype=float)
        mean = (weights * means).sum(0) / weights.sum()
        var = (weights * (stds**2 + (means - mean) ** 2)).sum(0) / weights.sum()
        out[name], out[f"{name}_std"] = mean, np.sqrt(var)
    return out


# ---------------------------------------------------------------------------- report
def _markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def _collect(run_dirs: Iterable[str | Path], *, evaluate: bool, log, **eval_kwargs) -> list[dict]:
    runs = []
    for run_dir in find_runs(run_dirs):
        run = load_run(run_dir)
        if evaluate and (run_dir / CHECKPOINT_FILE).is_file():
            log(f"evaluating {run_dir} ...")
            evaluation = evaluate_run(run_dir, **eval_kwargs)
            run["heatmap"] = evaluation.pop("heatmap")
            run["evaluation"] = evaluation
        run["fields"] = run_fields(run)
        runs.append(run)
    return runs


def build_report(
    run_dirs: Iterable[str | Path],
    out: str | Path,
    *,
    evaluate: bool = True,
    n_episodes: int = 10,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    force: bool = False,
    verbose: bool = False,
    **eval_kwargs,
) -> dict[str, Path]:
    """Write ``out/report.md`` and the figures for the given runs.

    Args:
        run_dirs: run directories (or directories to search for runs).
        out: output directory (created).

    Keyword Args:
        evaluate: evaluate runs with a checkpoint (cached); ``False`` reads caches only.
        n_episodes: held-out episodes per run.
        horizons: imagination horizons of the consistency table.
        force: recompute cached evaluations.
        verbose: print progress.
        **eval_kwargs: passed to :func:`~torchrl_dmwm.evaluation.evaluate_run`.

    Returns:
        ``{"report": path, <figure name>: path, ...}`` for every file written (figure names
        are the keys of :data:`FIGURES`).

    Raises:
        FileNotFoundError: if no run directory is found.
    """
    from torchrl_dmwm.evaluation.plots import plot_heatmaps, plot_lines

    def log(message: str) -> None:
        if verbose:
            print(message, file=sys.stderr)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_dirs = list(run_dirs)
    runs = _collect(
        run_dirs,
        evaluate=evaluate,
        log=log,
        n_episodes=n_episodes,
        horizons=horizons,
        force=force,
        **eval_kwargs,
    )
    if not runs:
        raise FileNotFoundError(f"no run directory found in {[str(p) for p in run_dirs]}.")
    groups = _groups(runs)
    varying = _varying(runs, ("imagination_horizon", "linn_depth"))
    written: dict[str, Path] = {}
    md = ["# DMWM evaluation report", ""]
    evaluated = [r for r in runs if r["evaluation"]]
    md.append(
        f"{len(runs)} runs in {len(groups)} groups (env, obs, algo, imagination horizon H, "
        f"LINN depth α; seeds aggregated). Held-out evaluation: {len(evaluated)} runs"
        + (
            f", {evaluated[0]['evaluation']['params']['n_episodes']} episodes each."
            if evaluated
            else "."
        )
    )
    others = _other_differences(runs)
    if others:
        md.append("")
        md.append(f"Note: the configs also differ in {', '.join(f'`{k}`' for k in others)}.")

    # -- runs
    md += ["", "## Runs", ""]
    rows = []
    for run in runs:
        f, s, e = run["fields"], run["summary"], run["evaluation"] or {}
        held_out = e.get("returns")
        rows.append(
            [
                f"`{run['dir']}`",
                f["algo"],
                f["env"],
                f["obs"],
                f["seed"],
                f["imagination_horizon"],
                f["linn_depth"],
                _fmt(s.get("final_return"), digits=1),
                _fmt(s.get("best_return"), digits=1),
                s.get("env_steps", "–"),
                s.get("episodes", "–"),
                _fmt(*_mean_std(held_out["per_episode"]), 1) if held_out else "–",
            ]
        )
    header = ["dir", "algo", "env", "obs", "seed", "H", "α", "final return", "best return"]
    md += _markdown_table(header + ["env steps", "episodes", "held-out return"], rows)

    # -- return curves
    md += ["", "## Return", ""]
    for xkey, name, xlabel in (
        ("env_steps", "returns_env_steps", "env steps"),
        ("episodes", "returns_episodes", "episodes"),
    ):
        panels: dict[str, list] = defaultdict(list)
        for _key, members in groups.items():
            curve = _return_curve(members, xkey)
            if curve is not None:
                label = f"{_label(members[0]['fields'], varying)} [{curve['seeds']} seeds]"
                panels[_panel(members[0]["fields"])].append({"label": label, **curve})
        if panels:
            written[name] = plot_lines(
                panels, out / FIGURES[name], xlabel=xlabel, ylabel="eval return"
            )
            md.append(f"![return vs {xlabel}]({FIGURES[name]})")
            md.append("")
    md.append("Mean ± std over seeds (one seed: ± std over its eval episodes).")

    # -- consistency (Table 2 format)
    md += ["", "## Logical consistency by imagination horizon (Table 2 / Appendix I format)", ""]
    table = {key: _consistency(members) for key, members in groups.items()}
    all_h = sorted({h for values in table.values() for h in values})
    if all_h:
        by_cell: dict[tuple, list[float]] = defaultdict(list)
        for key, values in table.items():
            for h, (mean, *_rest) in values.items():
                if not math.isnan(mean):
                    by_cell[(key[0], key[1], h)].append(mean)
        # bold the best group of an (env, obs, H) cell, where the groups differ
        best = {cell: max(v) for cell, v in by_cell.items() if max(v) > min(v)}
        rows, panels = [], defaultdict(list)
        for key, values in table.items():
            fields = groups[key][0]["fields"]
            cells = []
            for h in all_h:
                if h not in values:
                    cells.append("–")
                    continue
                mean, std, n, source = values[h]
                cell = _fmt(mean, std if n > 1 else None)
                if mean == best.get((key[0], key[1], h)):
                    cell = f"**{cell}**"
                cells.append(cell)
            sources = {v[3] for v in values.values()}
            n_max = max(v[2] for v in values.values())
            rows.append(
                [_panel(fields), _label(fields, varying), *cells, f"{n_max} {'/'.join(sources)}"]
            )
            hs = sorted(values)
            panels[_panel(fields)].append(
                {
                    "label": _label(fields, varying),
                    "x": hs,
                    "mean": [values[h][0] for h in hs],
                    "std": [values[h][1] for h in hs],
                }
            )
        md += _markdown_table(["Env", "Algo", *[f"H={h}" for h in all_h], "n"], rows)
        md += [
            "",
            "Mean ± std of the per-episode consistency C(φ^α) of imagined rollouts from "
            "posterior starts (pooled over the held-out episodes of all seeds; `seeds`: from "
            "`summary.json`, ± std over seeds). Bold: best per env and H.",
            "",
        ]
        written["consistency"] = plot_lines(
            panels,
            out / FIGURES["consistency"],
            xlabel="imagination horizon H",
            ylabel="logical consistency",
            marker="o",
        )
        md.append(f"![consistency by horizon]({FIGURES['consistency']})")
    else:
        md.append("_No consistency data (no evaluation and none in summary.json)._")

    # -- open-loop error
    md += ["", "## Open-loop prediction error", ""]
    open_loop = {key: _open_loop(members) for key, members in groups.items()}
    open_loop = {k: v for k, v in open_loop.items() if v is not None}
    if open_loop:
        panels = defaultdict(list)
        rows = []
        for key, err in open_loop.items():
            fields = groups[key][0]["fields"]
            steps = np.arange(1, err["horizon"] + 1)
            for name, what in (("obs_mse", "observation"), ("reward_mse", "reward")):
                panels[f"{_panel(fields)}: {what}"].append(
                    {
                        "label": _label(fields, varying),
                        "x": steps,
                        "mean": err[name],
                        "std": err[f"{name}_std"],
                    }
                )
            shown = [k for k in _OPEN_LOOP_STEPS if k <= err["horizon"]]
            rows.append(
                [
                    _panel(fields),
                    _label(fields, varying),
                    err["context"],
                    *[
                        f"{err['obs_mse'][k - 1]:.4g} / {err['reward_mse'][k - 1]:.4g}"
                        if k in shown
                        else "–"
                        for k in _OPEN_LOOP_STEPS
                    ],
                ]
            )
        md += _markdown_table(
            ["Env", "Algo", "context", *[f"step {k}" for k in _OPEN_LOOP_STEPS]], rows
        )
        md += [
            "",
            "Observation MSE (in the decoder's target space) / reward MSE, open-loop through the "
            "prior mean with the real actions after filtering `context` real steps.",
            "",
        ]
        written["open_loop"] = plot_lines(
            panels, out / FIGURES["open_loop"], xlabel="prediction step", ylabel="MSE"
        )
        md.append(f"![open-loop error]({FIGURES['open_loop']})")
    else:
        md.append("_No open-loop data (run the report without `--no-eval`)._")

    # -- LINN laws
    md += ["", "## LINN logic laws on held-out posteriors", ""]
    rows = []
    for _key, members in groups.items():
        # runs whose shortest episode had one step have no posterior transitions to score
        evals = [r["evaluation"] for r in members if (r["evaluation"] or {}).get("regularisers")]
        if not evals:
            continue
        fields = members[0]["fields"]
        regs = [e["regularisers"] for e in evals]
        names = [f"r{i}" for i in range(1, 15)] + ["mean"]
        chain = [e["global_chain"]["mean"] for e in evals]
        aucs = [e["logic_discrimination"]["auc"] for e in evals if "logic_discrimination" in e]
        rows.append(
            [
                _panel(fields),
                _label(fields, varying),
                *[f"{_mean_std([r[n] for r in regs])[0]:.3f}" for n in names],
                f"{_mean_std(chain)[0]:.3f}",
                f"{_mean_std(aucs)[0]:.3f}" if aucs else "-",
            ]
        )
    if rows:
        header = [
            "Env",
            "Algo",
            *[f"r{i}" for i in range(1, 15)],
            "mean",
            "global chain",
            "discrimination AUC",
        ]
        md += _markdown_table(header, rows)
        md += [
            "",
            "Regulariser values (lower is better; floor sigmoid(-κ) = 0.269 for κ = 1), the "
            "Eq. 11 global-chain diagnostic Sim(∧_t φ_t, T), and the AUC of true against "
            "mismatched next states (0.5: LINN has collapsed to IMPLY ≡ T), mean over seeds.",
        ]
    else:
        md.append("_No evaluation data._")

    # -- Figure 3
    md += ["", "## Logic heatmap (Figure 3)", ""]
    maps = []
    for _key, members in groups.items():
        arrays = [np.asarray(r["heatmap"]) for r in members if r["heatmap"] is not None]
        if not arrays or len({a.shape for a in arrays}) != 1:
            continue
        fields = members[0]["fields"]
        maps.append(
            {
                "title": f"{_panel(fields)} — {_label(fields, varying)}, α={arrays[0].shape[0]}",
                "data": np.mean(arrays, 0),
            }
        )
    if maps:
        written["heatmap"] = plot_heatmaps(maps, out / FIGURES["heatmap"])
        md.append(f"![logic heatmap]({FIGURES['heatmap']})")
        md += [
            "",
            "Strength Sim(IMPLY(s_i ∧ a_j, s_α), T) of each past state-action pair implying the "
            "last state of imagined rollouts of α steps (rows: actions a_j, columns: states "
            "s_i), mean over starts and seeds.",
        ]
    else:
        md.append("_No heatmap data (run the report without `--no-eval`)._")

    # -- sweeps
    md += ["", "## Sweeps", ""]
    any_sweep = False
    for field, symbol in _SWEEP_FIELDS.items():
        name = "sweep_horizon" if field == "imagination_horizon" else "sweep_depth"
        buckets: dict[tuple, dict] = defaultdict(lambda: defaultdict(list))
        for run in runs:
            f = run["fields"]
            fixed = tuple(f[n] for n in _GROUP_FIELDS if n != field)
            value = run["summary"].get("final_return")
            if value is None and run["evaluation"]:
                value = run["evaluation"]["returns"]["mean"]
            if f[field] is not None and value is not None:
                buckets[fixed][f[field]].append(float(value))
        panels = defaultdict(list)
        rows = []
        for fixed, by_value in buckets.items():
            if len(by_value) < 2:
                continue
            fields = dict(zip([n for n in _GROUP_FIELDS if n != field], fixed, strict=True))
            fields[field] = None
            xs = sorted(by_value)
            stats = [_mean_std(by_value[x]) for x in xs]
            others = [n for n in varying if n != field]
            panels[_panel(fields)].append(
                {
                    "label": _label(fields, others),
                    "x": xs,
                    "mean": [s[0] for s in stats],
                    "std": [s[1] for s in stats],
                }
            )
            rows.append(
                [
                    _panel(fields),
                    _label(fields, others),
                    ", ".join(
                        f"{symbol}={x}: {_fmt(m, s, 1)}"
                        for x, (m, s) in zip(xs, stats, strict=True)
                    ),
                ]
            )
        if panels:
            any_sweep = True
            written[name] = plot_lines(
                panels,
                out / FIGURES[name],
                xlabel="imagination horizon H"
                if field == "imagination_horizon"
                else "LINN depth α",
                ylabel="final return",
                marker="o",
            )
            md += [f"### Final return vs {symbol}", ""]
            md += _markdown_table(["Env", "Algo", "final return (mean ± std over seeds)"], rows)
            md += ["", f"![return vs {symbol}]({FIGURES[name]})", ""]
    if not any_sweep:
        md.append("_No runs differ only in imagination_horizon or linn.depth._")

    report = out / "report.md"
    report.write_text("\n".join(md) + "\n")
    written["report"] = report
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_dmwm.evaluation.report",
        description="Evaluation report (markdown + figures) of DMWM / Dreamer training runs.",
    )
    parser.add_argument("runs", nargs="+", help="run directories (or directories holding runs)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--episodes", type=int, default=10, help="held-out episodes per run")
    parser.add_argument(
        "--no-eval", action="store_true", help="no new evaluation: cached results and summaries"
    )
    parser.add_argument(
        "--horizons", type=int, nargs="+", default=list(DEFAULT_HORIZONS), help="imagination H"
    )
    parser.add_argument("--force", action="store_true", help="recompute cached evaluations")
    args = parser.parse_args(argv)
    # dm_control reads MUJOCO_GL when make_env first imports it: headless DMC pixels. (MuJoCo's
    # own renderer, MyoSuite's, read it at the package import: too late here, see above.)
    os.environ.setdefault("MUJOCO_GL", "egl")
    written = build_report(
        args.runs,
        args.out,
        evaluate=not args.no_eval,
        n_episodes=args.episodes,
        horizons=args.horizons,
        force=args.force,
        verbose=True,
    )
    print(f"wrote {written['report']} and {len(written) - 1} figures", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
