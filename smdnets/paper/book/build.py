"""Build the companion book: execute the notebooks with papermill, then run Jupyter Book.

``python -m smdnets.paper.book.build --profile cpu`` is what ``make book`` calls. Every notebook
named in ``book/_toc.yml`` under ``book/notebooks/`` is executed from its source in ``notebooks/``
into ``book/notebooks/`` with the chosen profile injected as the ``profile`` parameter, so the book
always renders notebooks executed by this run (runs themselves are cached by
:mod:`smdnets.engine.experiments`, which is what keeps a second build to minutes). The HTML build
runs with ``-W -n --keep-going`` so any warning, broken reference or failed page fails the build.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

__all__ = [
    "BuildRecord",
    "STATUS_NOTEBOOK",
    "SpotCheck",
    "build_history",
    "build_html",
    "copy_sources",
    "default_workers",
    "execute_notebooks",
    "hide_injected_parameters",
    "main",
    "toc_notebooks",
]


def _repo() -> Path:
    from smdnets.paper.book.repository import require_source_root

    return require_source_root("the book build")


def toc_notebooks(toc: Path | None = None) -> list[str]:
    """Names (without suffix) of the executed notebooks the table of contents refers to."""
    import yaml

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "file" and isinstance(value, str):
                    yield value
                else:
                    yield from walk(value)
        elif isinstance(node, list):
            for item in node:
                yield from walk(item)

    toc = toc or _repo() / "book" / "_toc.yml"
    files = walk(yaml.safe_load(toc.read_text()))
    return [Path(f).name for f in files if Path(f).parent.as_posix() == "book/notebooks"]


def copy_sources(workdir: Path, repo: Path | None = None) -> Path:
    """Copy the book's sources (config, pages, notebooks) into ``workdir`` for a separate build.

    Used by the tests to build a tiny book without touching the repository's own ``_build`` and
    ``book/notebooks``; the run store stays shared through ``$SMDNETS_RUNS``.
    """
    repo = repo or _repo()
    workdir.mkdir(parents=True, exist_ok=True)
    shutil.copy2(repo / "_config.yml", workdir / "_config.yml")
    ignore = shutil.ignore_patterns("notebooks", ".ipynb_checkpoints")
    shutil.copytree(repo / "book", workdir / "book", ignore=ignore, dirs_exist_ok=True)
    shutil.copytree(repo / "notebooks", workdir / "notebooks", dirs_exist_ok=True)
    return workdir


def execute_notebooks(
    names: list[str], *, profile: str, root: Path | None = None, log=print
) -> dict[str, float]:
    """Execute ``<root>/notebooks/<name>.ipynb`` into ``<root>/book/notebooks`` with papermill.

    Returns the seconds each notebook took.
    """
    import papermill

    root = root or _repo()
    out_dir = root / "book" / "notebooks"
    out_dir.mkdir(parents=True, exist_ok=True)
    timings = {}
    for name in names:
        src = root / "notebooks" / f"{name}.ipynb"
        if not src.is_file():
            raise FileNotFoundError(f"book/_toc.yml lists {name} but {src} does not exist")
        dst = out_dir / f"{name}.ipynb"
        tmp = dst.with_suffix(".partial.ipynb")
        start = time.perf_counter()
        log(f"[book] executing notebooks/{name}.ipynb (profile={profile})")
        papermill.execute_notebook(
            str(src),
            str(tmp),
            parameters={"profile": profile},
            kernel_name="python3",
            cwd=str(root),
            progress_bar=False,
        )
        hide_injected_parameters(tmp)
        os.replace(tmp, dst)
        timings[name] = time.perf_counter() - start
        log(f"[book] {name}: {timings[name]:.1f} s")
    return timings


def hide_injected_parameters(path: Path) -> None:
    """Tag papermill's injected-parameters cell of an executed notebook ``hide-input``: the page
    shows the notebook's own ``parameters`` cell, and the values this build passed stay one
    click away ("show code cell source") instead of a second visible parameters cell."""
    import nbformat

    nb = nbformat.read(path, as_version=4)
    changed = False
    for cell in nb.cells:
        tags = cell.metadata.get("tags", [])
        if "injected-parameters" in tags and "hide-input" not in tags:
            cell.metadata["tags"] = [*tags, "hide-input"]
            changed = True
    if changed:
        nbformat.write(nb, path)


def build_html(*, root: Path | None = None, builder: str = "html") -> Path:
    """Run ``jupyter-book build`` over ``root`` with warnings as errors; returns the HTML dir."""
    root = root or _repo()
    exe = Path(sys.executable).with_name("jupyter-book")
    toc = root / "book" / "_toc.yml"
    cmd = [str(exe), "build", str(root), "--toc", str(toc), "-W", "-n", "--keep-going"]
    cmd += ["--builder", builder]
    subprocess.run(cmd, check=True, cwd=root)
    return root / "_build" / "html"


#: The notebook that reports the build's spot-check (executed after it).
STATUS_NOTEBOOK = "reproduction_status"


class SpotCheck:
    """The build's retrain of one committed shard from scratch, in a process beside the
    notebooks (one thread), in an empty store ``<runs>/spot-check/``; its result goes to
    ``<runs>/spot_check-<profile>.json``, which the status page reads."""

    def __init__(self, profile: str, name: str, process, record: Path):
        self.profile, self.name, self.process, self.record = profile, name, process, record

    @staticmethod
    def record_path(profile: str, runs: Path) -> Path:
        return Path(runs) / f"spot_check-{profile}.json"

    @classmethod
    def start(cls, profile: str, runs: Path):
        """Start the spot-check of the shard the commit chooses; None without shards."""
        from smdnets.paper.reference.spot_check import spot_check_choice

        name = spot_check_choice(profile)
        if name is None:
            return None
        store = Path(runs) / "spot-check"
        shutil.rmtree(store, ignore_errors=True)  # from scratch, every build
        record = cls.record_path(profile, runs)
        record.unlink(missing_ok=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        cmd = [
            sys.executable,
            "-m",
            "smdnets.paper.reference.reproduce",
            "--profile",
            profile,
            "--spot-check",
            name,
            "--runs-dir",
            str(store),
            "--record",
            str(record),
        ]
        print(f"[book] spot-check: retraining the committed shard {name} from scratch")
        return cls(profile, name, subprocess.Popen(cmd, env=env), record)

    def wait(self) -> dict:
        """The result: the record's fields plus ``ok`` and the printed ``line``."""
        import json

        from smdnets.paper.reference.spot_check import spot_check_line

        code = self.process.wait()
        try:
            result = json.loads(self.record.read_text())
        except (OSError, ValueError):
            result = {
                "shard": self.name,
                "identical": 0,
                "total": 0,
                "differ": [f"the spot-check process failed (exit {code})"],
            }
            from smdnets.files import atomic_write_json

            atomic_write_json(self.record, result, indent=1)
        line = spot_check_line(result)
        ok = code == 0 and result["total"] > 0 and result["identical"] == result["total"]
        print(f"[book] {line}")
        return {**result, "ok": ok, "line": line}


def default_workers() -> int:
    """One one-thread training per usable core (``os.sched_getaffinity``), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _make_start() -> float | None:
    try:
        return float(os.environ["SMDNETS_MAKE_START"])
    except (KeyError, ValueError):
        return None


class BuildRecord:
    """Wall times of one book build, per phase, saved as ``book_build-<profile>.json`` in the run
    store (the reference results' provenance reads it)."""

    def __init__(self, *, profile: str, workers: int):
        self.profile, self.workers = profile, workers
        self.started = time.time()
        self.phases: dict[str, float] = {}
        self.jobs: list[dict] = []
        self.notebooks: dict[str, float] = {}
        self.spot_check: dict | None = None

    @contextmanager
    def phase(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.phases[name] = round(time.perf_counter() - start, 1)

    def wall_s(self) -> float:
        return time.time() - self.started

    def as_dict(self) -> dict:
        from smdnets.engine.experiments import environment

        return {
            "profile": self.profile,
            "workers": self.workers,
            "seeds_env": os.environ.get("SMDNETS_SEEDS") or None,
            "start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.started)),
            "end": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "wall_s": round(self.wall_s(), 1),
            "phases_s": self.phases,
            "notebooks_s": {k: round(v, 1) for k, v in self.notebooks.items()},
            "jobs": self.jobs,
            "environment": environment(),
            "spot_check": None
            if self.spot_check is None
            else {k: self.spot_check.get(k) for k in ("shard", "identical", "total", "seconds")},
            "cpu_count": os.cpu_count(),
            # `make book` passes the time it started (before the install step)
            "make_start": _make_start(),
            "make_wall_s": round(time.time() - start, 1) if (start := _make_start()) else None,
        }

    def save(self, runs_dir: Path) -> Path:
        """Append this build to ``<runs>/book_build-<profile>.json`` (``{"history": [...]}``,
        oldest first: the first entry is the build that trained the store's runs)."""
        from smdnets.files import atomic_write_json

        path = runs_dir / f"book_build-{self.profile}.json"
        atomic_write_json(path, {"history": [*build_history(path), self.as_dict()]})
        return path


def build_history(path: Path) -> list[dict]:
    """The builds recorded in a ``book_build-<profile>.json`` (an older single-record file
    counts as one build); [] when absent or unreadable."""
    import json

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return []
    if isinstance(data, dict) and isinstance(data.get("history"), list):
        return data["history"]
    return [data] if isinstance(data, dict) else []


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--profile", default=None, help="tiny | cpu | paper (default $SMDNETS_PROFILE or cpu)"
    )
    parser.add_argument("--execute-only", action="store_true", help="skip the HTML build")
    parser.add_argument("--html-only", action="store_true", help="skip notebook execution")
    parser.add_argument(
        "--only", nargs="+", action="extend", help="execute only these notebooks (repeatable)"
    )
    parser.add_argument("--workdir", type=Path, help="build a copy of the book in this folder")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel one-thread trainings (prefetch); default: the usable cores",
    )
    parser.add_argument("--no-prefetch", action="store_true", help="train inside the notebooks")
    args = parser.parse_args(argv)
    from smdnets.engine.config import resolve_profile
    from smdnets.engine.runtime import pin_cpu_isa

    pin_cpu_isa()  # the training workers and the notebook kernels inherit it

    args.profile = resolve_profile(args.profile)
    repo = _repo()
    os.environ["SMDNETS_PROFILE"] = args.profile
    # notebooks run with their own working directory: pin the stores to absolute paths
    os.environ.setdefault("SMDNETS_RUNS", str(repo / "runs"))
    os.environ.setdefault("SMDNETS_DATA", str(repo / "data"))
    # a non-interactive MPLBACKEND would override the kernels' inline backend: no figures
    os.environ.pop("MPLBACKEND", None)
    root = copy_sources(args.workdir.resolve()) if args.workdir else repo
    workers = args.workers or default_workers()
    record = BuildRecord(profile=args.profile, workers=workers)
    runs = Path(os.environ["SMDNETS_RUNS"])
    spot = None
    if not args.html_only:
        if not args.no_prefetch and not args.only:
            from smdnets.paper.reference.schedule import prefetch
            from smdnets.paper.reference.shards import hydrate

            with record.phase("trainings and evaluations"):
                hydrate(args.profile, runs_dir=runs)  # the figures' runs, from their shards
                spot = SpotCheck.start(args.profile, runs)
                jobs = prefetch(profile=args.profile, workers=workers)
            record.jobs = [{"preset": p, "seed": s, "s": round(t, 1)} for _, (p, s, t) in jobs]
        names = args.only or toc_notebooks(root / "book" / "_toc.yml")
        # the status page reports the spot-check: it runs after it, last
        last = [n for n in names if n == STATUS_NOTEBOOK and spot is not None]
        with record.phase("notebooks"):
            first = [n for n in names if n not in last]
            record.notebooks = execute_notebooks(first, profile=args.profile, root=root)
            if spot is not None:
                record.spot_check = spot.wait()
            record.notebooks.update(execute_notebooks(last, profile=args.profile, root=root))
    if not args.execute_only:
        with record.phase("html"):
            build_html(root=root)
    path = record.save(runs)
    print(f"[book] done in {record.wall_s():.0f} s (profile={args.profile}); times in {path}")
    if record.spot_check is not None and not record.spot_check.get("ok"):
        print(f"[book] FAILED: {record.spot_check.get('line')}", file=sys.stderr)
        return 1
    if not (args.html_only or args.execute_only or args.only):
        # a full build: its results become book/results/<profile>/ (compared by the next one)
        from smdnets.paper.reference.result_files import publish

        history = build_history(path)
        published = publish(args.profile, runs_dir=runs, history=history, root=root)
        if published is not None:
            print(f"[book] results of this build in {published}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
