"""The book's performance page, rendered from the files that ``smdnets bench`` writes.

``notebooks/performance.ipynb`` calls these functions; nothing on the page is typed by hand.
A benchmark ``<name>`` is the set ``<name>.csv`` (its table), ``<name>.txt`` (how it was
measured) and ``<name>.json`` (provenance: machine, git commit and dirty flag, mode, command,
wall time); the committed folder is ``book/bench`` (``make bench`` refreshes it). The loader only
reads files: it runs no benchmark.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from smdnets.bench.common import DISPLAY
from smdnets.bench.runner import BENCHMARKS, default_out_dir
from smdnets.plotting import style_memory_time_axes

__all__ = [
    "BenchResult",
    "commands_markdown",
    "commits_since",
    "load",
    "machine_table",
    "measured_line",
    "plot_full_predict",
    "plot_full_train",
    "plot_head",
    "plot_predict",
    "provenance_table",
    "shown",
    "full_predict_verdict",
    "full_train_verdict",
]

#: Keys every ``<name>.json`` holds (tests/test_bench_page.py checks the committed files).
PROVENANCE_KEYS = ("name", "mode", "command", "threads", "wall_s", "started", "git", "machine")


@dataclass
class BenchResult:
    """One benchmark's files.

    Args:
        name: the benchmark (a key of :data:`smdnets.bench.runner.BENCHMARKS`).
        table: its CSV (one row per measured configuration; times in s, memory in MiB/GiB).
        notes: lines of its ``.txt`` (what was measured, how).
        provenance: its ``.json`` (empty when missing).
    """

    name: str
    table: pd.DataFrame
    notes: list[str] = field(default_factory=list)
    provenance: dict = field(default_factory=dict)


def load(bench_dir: str | os.PathLike | None = None) -> dict[str, BenchResult]:
    """Every benchmark with a CSV in ``bench_dir``, in the order of
    :data:`smdnets.bench.runner.BENCHMARKS` (then any others by name).

    Args:
        bench_dir: the folder (default :func:`smdnets.bench.runner.default_out_dir`, i.e.
            ``book/bench`` in a source checkout).

    Returns:
        name -> :class:`BenchResult`.

    Raises:
        FileNotFoundError: the folder holds no benchmark CSV.
    """
    folder = default_out_dir() if bench_dir is None else Path(bench_dir)
    names = sorted(p.stem for p in folder.glob("*.csv"))
    order = {n: i for i, n in enumerate(BENCHMARKS)}
    names.sort(key=lambda n: (order.get(n, len(order)), n))
    if not names:
        raise FileNotFoundError(
            f"no benchmark files in {folder}; run 'make bench' (smdnets bench --out {folder})"
        )
    out = {}
    for n in names:
        txt, js = folder / f"{n}.txt", folder / f"{n}.json"
        out[n] = BenchResult(
            name=n,
            table=pd.read_csv(folder / f"{n}.csv"),
            notes=txt.read_text().splitlines() if txt.is_file() else [],
            provenance=json.loads(js.read_text()) if js.is_file() else {},
        )
    return out


def machine(bench_dir: str | os.PathLike | None = None) -> dict:
    """``machine.json`` of the folder (the machine of its last run)."""
    folder = default_out_dir() if bench_dir is None else Path(bench_dir)
    return json.loads((folder / "machine.json").read_text())


def machine_table(results: dict[str, BenchResult]) -> pd.DataFrame:
    """The distinct machines the benchmarks ran on (CPU, cores, memory, GPU, versions)."""
    rows = []
    for r in results.values():
        m = r.provenance.get("machine", {})
        rows.append(
            {
                "CPU": m.get("cpu"),
                "logical CPUs": m.get("logical_cpus"),
                "memory (GiB)": m.get("memory_gib"),
                "GPU": m.get("cuda") or "none",
                "python": m.get("python"),
                "torch": m.get("torch"),
                "platform": m.get("platform"),
            }
        )
    return pd.DataFrame(rows).drop_duplicates().reset_index(drop=True)


def provenance_table(results: dict[str, BenchResult]) -> pd.DataFrame:
    """One row per benchmark: when, on which commit, in which mode, with which command.

    Columns: benchmark, mode, measured (UTC start), commit (12 hex digits), dirty, threads,
    load (1-min load average at start and end on the machine), wall (s). The commands are
    long: :func:`commands_markdown` lists them as code, not in a table cell.
    """
    rows = []
    for name, r in results.items():
        p = r.provenance
        git, m = p.get("git", {}), p.get("machine", {})
        load = m.get("loadavg_1_5_15", [None])[0], m.get("loadavg_at_end", [None])[0]
        rows.append(
            {
                "benchmark": name,
                "mode": p.get("mode", "unknown"),
                "measured": p.get("started", "unknown"),
                "commit": (git.get("commit") or "unknown")[:12],
                "dirty": git.get("dirty"),
                "threads": p.get("threads"),
                "load start/end": f"{load[0]} / {load[1]}",
                "wall (s)": p.get("wall_s"),
            }
        )
    return pd.DataFrame(rows)


def commands_markdown(results: dict[str, BenchResult]) -> str:
    """Markdown: the command that measured each benchmark, one code block per distinct one."""
    by_command: dict[str, list[str]] = {}
    for name, r in results.items():
        by_command.setdefault(r.provenance.get("command", "unknown"), []).append(name)
    return "\n\n".join(
        f"{', '.join(f'`{n}`' for n in names)}:\n\n```console\n{command}\n```"
        for command, names in by_command.items()
    )


def commits_since(commit: str | None) -> int | None:
    """How many commits the checkout's HEAD is ahead of ``commit`` (None without git, or when
    ``commit`` is not in its history)."""
    import subprocess
    from pathlib import Path

    if not commit:
        return None
    try:
        done = subprocess.run(
            ["git", "rev-list", "--count", f"{commit}..HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return int(done.stdout.strip()) if done.returncode == 0 and done.stdout.strip() else None


def measured_line(result: BenchResult) -> str:
    """Markdown for the line above a benchmark's table: when, at which commit and on which
    machine it was measured, and whether the code has changed since (then its figures may be
    stale: ``make bench`` measures again)."""
    prov = result.provenance
    git, machine = prov.get("git") or {}, prov.get("machine") or {}
    commit = git.get("commit")
    where = machine.get("cpu") or "an unrecorded CPU"
    line = (
        f"Measured {prov.get('started', '?')} at commit `{(commit or '?')[:10]}`"
        f"{' (with uncommitted changes)' if git.get('dirty') else ''} on {where}, "
        f"{prov.get('threads', '?')} thread(s), {prov.get('mode', '?')} mode."
    )
    behind = commits_since(commit)
    if behind:
        line += (
            f" **The code is {behind} commit(s) newer**: these figures are of the older "
            "code (`make bench` measures again)."
        )
    elif behind == 0:
        line += " The code is that commit's."
    return line


def shown(result: BenchResult) -> pd.DataFrame:
    """The benchmark's table with its displayed columns (``DISPLAY``), fractional numbers
    rounded to 3 significant digits. A ``ru_maxrss`` column with one value for most rows is
    left out: it is the peak of the process that ran them all, not of each row (the row's own
    peak is ``peak_anon``)."""
    df = result.table
    cols = [c for c in DISPLAY.get(result.name, df.columns) if c in df.columns]
    for c in [c for c in cols if c.startswith("ru_maxrss")]:
        values = df[c].dropna()
        if len(values) > 2 and values.value_counts().iloc[0] > len(values) / 2:
            cols.remove(c)
    view = df[cols].copy()
    for c in view.columns:
        if pd.api.types.is_float_dtype(view[c]):
            view[c] = view[c].map(_round3)
    return view


def full_predict_verdict(
    result: BenchResult,
    *,
    impl: str | None = None,
    time_ratio: float = 0.5,
    memory_ratio: float = 1.15,
) -> str:
    """Markdown: the dense-predict targets judged from the table (issue targets: time <= half
    the official at every measured scale, peak RSS at x8 within 15 % of x1).

    Args:
        result: the ``full_predict`` benchmark; its first ``impl`` is the package's default.
        impl: the rows to judge (default: the first ``impl``, the float32 default).
        time_ratio: the largest allowed ``time_vs_official``.
        memory_ratio: the largest allowed peak RSS at x8 over x1.
    """
    df = result.table
    impl = df["impl"].iloc[0] if impl is None else impl
    if impl not in set(df["impl"]):
        raise ValueError(f"no rows of {impl!r}; the table has {list(dict.fromkeys(df['impl']))}")
    new = df[df["impl"] == impl].sort_values("scale")
    ratios = new.dropna(subset=["official_s"])
    parts = []
    if len(ratios):
        worst = ratios.loc[ratios["time_vs_official"].idxmax()]
        ok = bool((ratios["time_vs_official"] <= time_ratio).all())
        scales = ", ".join(f"x{s:g}" for s in ratios["scale"])
        parts.append(
            f"time <= {time_ratio:g} x the official at every measured scale ({scales}): "
            f"**{'met' if ok else 'not met'}** (worst: x{worst['scale']:g}, "
            f"{worst['time_vs_official']:.2f} x the official time)."
        )
    top = new.iloc[-1]
    growth = top["peak_rss_gib"] / new.iloc[0]["peak_rss_gib"]
    if top["scale"] >= 8:
        verdict = "met" if growth <= memory_ratio else "not met"
        parts.append(
            f"Peak RSS at x8 / x1 = {growth:.3f}, target <= {memory_ratio:g}: **{verdict}**."
        )
    else:
        parts.append(
            f"Peak RSS at x{top['scale']:g} / x1 = {growth:.3f} (x8 not measured in this mode)."
        )
    return " ".join(parts)


def full_train_verdict(result: BenchResult, *, row: int = 0) -> str:
    """Markdown: one training step row (default the first, float32) against the official time
    and its target."""
    row = result.table.iloc[row]
    if pd.isna(row["official_s"]):
        return (
            f"{row['median_s']:.1f} s, not the official size (input, N or head differ): no verdict."
        )
    verdict = "met" if row["median_s"] <= row["target_s"] else "not met"
    return (
        f"{row['median_s']:.1f} s, {row['time_vs_official']:.2f} x the official "
        f"{row['official_s']:g} s; target <= {row['target_s']:g} s: **{verdict}**."
    )


def _round3(v):
    """3 significant digits; whole numbers (counts, sizes) are kept as they are."""
    if pd.isna(v) or float(v).is_integer():
        return v
    return float(f"{v:.3g}")


def _axes(ncols: int = 2, width: float = 10.0):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, ncols, figsize=(width, 3.6))
    return fig, axes


def plot_full_predict(result: BenchResult):
    """Full-width dense prediction vs scale: time and peak RSS, ours against the official code."""
    df = result.table
    fig, (ax1, ax2) = _axes()
    for impl, sel in df.groupby("impl", sort=False):
        sel = sel.sort_values("scale")
        ax1.plot(sel["scale"], sel["median_s"], marker="o", label=impl)
        ax2.plot(sel["scale"], sel["peak_rss_gib"], marker="o", label=impl)
    off = df.dropna(subset=["official_s"]).drop_duplicates("scale").sort_values("scale")
    if len(off):
        ax1.plot(
            off["scale"], off["official_s"], marker="s", ls="--", color="k", label="official code"
        )
        ax1.plot(
            off["scale"],
            off["official_s"] / 2,
            ls=":",
            color="grey",
            label="target: half the official time",
        )
        ax2.plot(
            off["scale"],
            off["official_peak_gib"],
            marker="s",
            ls="--",
            color="k",
            label="official code",
        )
    ax1.set(
        xscale="log",
        yscale="log",
        xlabel="output scale (x input 256x512)",
        ylabel="time (s)",
        title="dense predict time",
    )
    ax2.set(
        xscale="log",
        xlabel="output scale",
        ylabel="peak RSS (GiB)",
        title="peak resident memory (fresh process)",
    )
    ax2.set_ylim(bottom=0)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)


def plot_full_train(result: BenchResult):
    """Full-width training step per row (float32, bf16 estimate), the official code and the
    target."""
    import matplotlib.pyplot as plt

    df = result.table
    row = df.iloc[0]
    labels = [str(i) for i in df["impl"]]
    values = list(df["median_s"])
    colors = [f"C{k}" for k in range(len(values))]
    if pd.notna(row.get("official_s")):
        labels.append("official code")
        values.append(row["official_s"])
        colors.append("k")
    fig, ax = plt.subplots(figsize=(7, 1.2 + 0.45 * len(values)))
    ax.barh(labels, values, color=colors)
    ax.axvline(row.get("target_s", 20.0), ls=":", color="grey", label="target")
    ax.set(
        xlabel="seconds per step",
        title=f"training step, input {row['input']}, GT "
        f"{row['gt_size']}, N = {int(row['points']):,}",
    )
    ax.invert_yaxis()
    ax.legend(fontsize=7)
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)


def plot_predict(result: BenchResult):
    """Tiny-model dense prediction vs output size: peak memory and time per method."""
    df = result.table
    df = df[~df["method"].astype(str).str.startswith("sweep")]
    fig, (ax1, ax2) = _axes()
    for method, sel in df.groupby("method", sort=False):
        sel = sel.dropna(subset=["median_s"]).sort_values("out_mpx")
        if sel.empty:
            continue
        ax1.plot(sel["out_mpx"], sel["peak_anon_mib"], marker="o", label=method)
        ax2.plot(sel["out_mpx"], sel["median_s"], marker="o", label=method)
    style_memory_time_axes(
        ax1, ax2, memory_title="peak anonymous RSS (fresh process)", time_title="time (median)"
    )
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)


def plot_head(result: BenchResult):
    """SMD head throughput (GFLOP/s) per implementation and pass, with the GEMM rate."""
    import matplotlib.pyplot as plt

    df = result.table
    fig, ax = plt.subplots(figsize=(6, 2.8))
    labels = [
        f"{i} ({p})" if i != "torch.matmul" else "torch.matmul (largest layer)"
        for i, p in zip(df["impl"], df["pass"])
    ]
    ax.barh(labels, df["gflops"], color="C0")
    ax.set(xlabel="GFLOP/s (1 thread)", title="SMD head throughput")
    ax.invert_yaxis()
    fig.tight_layout()
    from smdnets.figure_style import legible

    return legible(fig)
