"""The book build's scheduler: dependencies, longest-first order, the KITTI fine-tunings."""

import json

from smdnets.engine import experiments
from smdnets.paper.reference import schedule
from smdnets.paper.reference.schedule import PrefetchJob, run_jobs
from smdnets.paper.tables import real as real_tables
from smdnets.paper.tables import synthetic as synthetic_tables


def _job(args):
    return args, 0, 0.0


def test_run_jobs_waits_for_parents_and_takes_the_longest_ready_job_first():
    jobs = [
        PrefetchJob(("short",), _job, "short", 1.0),
        PrefetchJob(("long",), _job, "long", 5.0),
        PrefetchJob(("child",), _job, "child", 9.0, after=("long",)),
        PrefetchJob(("eval",), _job, "eval", 0.0, after=("short",)),
        PrefetchJob(("orphan",), _job, "orphan", 2.0, after=("not queued",)),
    ]
    order = [key[0] for key, _ in run_jobs(jobs, workers=1, log=lambda _: None)]
    assert order == ["long", "child", "orphan", "short", "eval"]
    done = [key[0] for key, _ in run_jobs(jobs, workers=2, log=lambda _: None)]
    assert sorted(done) == sorted(order)
    assert done.index("child") > done.index("long") and done.index("eval") > done.index("short")


def test_prefetch_trains_the_kitti_fine_tunings_after_their_parents(tmp_path, monkeypatch):
    parents = [
        r
        for r in synthetic_tables.rows("table4")
        if r.preset in real_tables.TABLE7_PRESETS.values()
    ]
    parents = [r for r in parents if r.eval_split is None]  # in-domain rows: one per parent
    assert len(parents) == 3
    monkeypatch.setitem(synthetic_tables.TABLE_ROWS, "table4", parents)
    runs = tmp_path / "runs"
    lines = []
    done = schedule.prefetch(["table4", "table5"], profile="tiny", seeds=(0,), runs_dir=runs,
                           workers=2, log=lines.append)  # fmt: skip
    plan = real_tables.table5_plan(profile="tiny", runs_dir=runs)
    order = [key for key, _ in done]
    assert len(order) == 6, lines
    for row in plan.rows:
        config = experiments.resolve(row.preset, "tiny", {"optim.seed": 0, **plan.overrides})
        run_dir = experiments.run_dir_for(config, real_tables.plan_store(plan, runs))
        assert json.loads((run_dir / "summary.json").read_text())["finished"], run_dir
        parent = next(r for r in parents if r.preset == config.optim.init_from)
        ft = next(i for i, k in enumerate(order) if k[0] == "table5" and k[1].preset == row.preset)
        assert ft > order.index((parent, 0))
        assert (run_dir / "real_evals.json").is_file()  # evaluated too: the notebook reads it
