"""Result shards of the reference plan: the file format, the checks on reading, the plan's
acceptance rules, the run keys of other numerics, and one tiny plan end to end (freeze, train
two shards, read them back as the book does, spot-check, hydrate)."""

import gzip
import json
import math
import shutil
from pathlib import Path

import pandas as pd
import pytest
import torch

from smdnets.engine import experiments
from smdnets.engine.runtime import REFERENCE_NUMERICS, numerics_tag
from smdnets.paper.reference import (
    acceptance,
    committed,
    plan_page,
    reproduce,
    shard_format,
    shards,
    spot_check,
)
from smdnets.paper.reference.freeze import freeze
from smdnets.paper.tables.synthetic import PER_IMAGE, evaluate_row, rows


def _shard(**kw) -> dict:
    base = {
        "version": shard_format.SHARD_VERSION, "name": "p/seed0", "preset": "p", "seed": 0,
        "train_log": {"step": [10, 20], "loss": [2.5, 1.25], "time": [1.0, 2.0]},
        "evaluations": {"test/none/gt": {"tables": ["table1"],
                                         "metrics": {"EPE_avg": 1.5, "n_images": 2},
                                         "per_image": {"name": ["a", "b"],
                                                       "EPE": [1.0, float("nan")]}}},
        "figures": {"fig3": {"params": {"band": 3}, "values": {"s": {"band": [0.5]}}}},
    }  # fmt: skip
    return {**base, **kw}


def test_shard_bytes_are_deterministic_and_round_trip(tmp_path):
    shard = _shard()
    a, b = (
        shard_format.shard_bytes(shard),
        shard_format.shard_bytes(dict(reversed(list(shard.items())))),
    )
    assert a == b  # key order and time of writing do not matter (gzip mtime 0)
    assert gzip.decompress(a)[:1] == b"{"
    path = tmp_path / "s.json.gz"
    path.write_bytes(a)
    back = shard_format.read_shard(path, sha256=__import__("hashlib").sha256(a).hexdigest())
    assert back["train_log"] == shard["train_log"]
    assert math.isnan(back["evaluations"]["test/none/gt"]["per_image"]["EPE"][1])
    assert "_weights" not in json.loads(
        gzip.decompress(shard_format.shard_bytes({**shard, "_weights": 1}))
    )


def test_read_shard_names_the_file_and_the_fix(tmp_path):
    path = tmp_path / "p" / "seed0.json.gz"
    with pytest.raises(shard_format.ShardError, match="seed0.json.gz cannot be read"):
        shard_format.read_shard(path)
    path.parent.mkdir()
    path.write_bytes(shard_format.shard_bytes(_shard()))
    with pytest.raises(shard_format.ShardError, match="fails its sha256 check.*git checkout"):
        shard_format.read_shard(path, sha256="0" * 64)
    path.write_bytes(b"not gzip")
    with pytest.raises(shard_format.ShardError, match="not a gzip-compressed JSON shard"):
        shard_format.read_shard(path)
    path.write_bytes(shard_format.shard_bytes(_shard(version=99)))
    with pytest.raises(shard_format.ShardError, match="version 99"):
        shard_format.read_shard(path)


def test_shard_numbers_leave_times_out_and_name_every_value():
    numbers = shard_format.shard_numbers(_shard())
    assert numbers["train_log/loss/1"] == 1.25
    assert not any(k.startswith("train_log/time") for k in numbers)
    assert numbers["test/none/gt/EPE_avg"] == 1.5
    assert numbers["test/none/gt/a/EPE"] == 1.0
    assert numbers["fig3/values/s/band/0"] == 0.5 and numbers["fig3/params/band"] == 3
    assert len(numbers) == 4 + 2 + 2 + 2  # step x2, loss x2; 2 metrics; 2 per-image; 2 figure


def test_training_path_hash_ignores_docstrings_comments_and_layout(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "engine").mkdir(parents=True)
    (pkg / "mod.py").write_text('"""Doc."""\n\ndef f(x):\n    """Say."""\n    return x + 1\n')
    (pkg / "engine" / "train.py").write_text("STEPS = 1000\n")
    h = shard_format.training_path_hash(pkg)
    (pkg / "mod.py").write_text('"""Other doc."""\n# a comment\ndef f(x):\n    return (x +\n 1)\n')
    assert shard_format.training_path_hash(pkg) == h
    (pkg / "mod.py").write_text("def f(x):\n    return x + 2\n")
    assert shard_format.training_path_hash(pkg) != h
    (pkg / "mod.py").write_text('"""Doc."""\n\ndef f(x):\n    """Say."""\n    return x + 1\n')
    (pkg / "cli.py").write_text("print('not a training module')\n")  # not in the path
    assert shard_format.training_path_hash(pkg) == h


def test_numerics_tag_and_run_keys_of_other_numerics(tmp_path):
    assert torch.get_num_threads() == 1, "the suite runs with OMP_NUM_THREADS=1 (make test)"
    assert numerics_tag() == ""  # the suite runs on the reference numerics (conftest pins)
    config = experiments.resolve("unet-bimodal-random", "tiny")
    plain = experiments.run_dir_for(config, tmp_path)
    try:
        torch.set_num_threads(2)
        assert numerics_tag().endswith("t2")
        other = experiments.run_dir_for(config, tmp_path)
        assert other.name == f"{plain.name}-{numerics_tag()}"
        plain.mkdir(parents=True)  # an unfinished reference run: never resumed by other numerics
        assert experiments.run_dir_for(config, tmp_path) == other
        (plain / "summary.json").write_text(json.dumps({"finished": True}))
        assert experiments.run_dir_for(config, tmp_path) == plain  # finished: safe to read
    finally:
        torch.set_num_threads(1)
    assert REFERENCE_NUMERICS["threads"] == 1


@pytest.fixture(scope="module")
def tiny_plan(tmp_path_factory):
    """A frozen tiny plan (seed 0) in a results root of its own, with two shards trained."""
    import os

    root = tmp_path_factory.mktemp("results")
    runs = tmp_path_factory.mktemp("runs")
    old = os.environ.get(committed.RESULTS_ENV)
    os.environ[committed.RESULTS_ENV] = str(root)
    try:
        plan = freeze(profile="tiny", seeds=[0], test_pairs={"test": 4, "ood": 4},
                      sizing={"note": "test"}, runs_dir=runs, require_clean=False)  # fmt: skip
        written = reproduce.reproduce(profile="tiny", presets=["psm-original",
                                      "psm-bimodal-dda10"], workers=1, runs_dir=runs,
                                      log=lambda *_: None)  # fmt: skip
        yield {"root": root, "runs": runs, "plan": plan, "written": written}
    finally:
        if old is None:
            os.environ.pop(committed.RESULTS_ENV, None)
        else:
            os.environ[committed.RESULTS_ENV] = old


@pytest.mark.slow
def test_tiny_plan_freeze_and_progress(tiny_plan):
    plan = tiny_plan["plan"]
    assert plan["seeds"] == [0] and plan["path_hash"] == shard_format.training_path_hash()
    assert len(plan["shards"]) == 24  # 21 trainings of Tables 1-4 (+7) and 3 fine-tunings
    assert sorted(tiny_plan["written"]) == ["psm-bimodal-dda10/seed0", "psm-original/seed0"]
    assert committed.progress("tiny") == (2, 24)
    assert committed.interim("tiny") == "interim (2 of 24 shards)"
    assert committed.label("held", "tiny") == "held, interim (2 of 24 shards)"
    assert committed.complete_seeds("tiny") == ()
    with pytest.raises(shard_format.ShardError, match="never rewritten"):
        freeze(profile="tiny", seeds=[0], test_pairs={}, sizing={}, require_clean=False)
    original = next(s for s in plan["shards"] if s["name"] == "psm-original/seed0")
    assert "table4:test/bf/gt/first4" in original["evaluations"]  # BF / SM share the run
    assert "table7:middlebury:trainingQ/none/gt/first4" in original["evaluations"]
    assert original["figures"] == ["fig1"]


@pytest.mark.slow
def test_book_reads_the_committed_shard_as_it_would_compute_it(tiny_plan):
    for row in [r for r in rows("table4") if r.preset.startswith("psm-original")]:
        raw = committed.reference_evaluation(row, profile="tiny", seed=0)
        assert raw is not None, row
        assert raw["per_image"].columns[:2].tolist() == ["eval", "name"]
        read = evaluate_row(row, profile="tiny", seed=0, runs_dir="/nonexistent")  # from the shard
        direct = evaluate_row(row, profile="tiny", seed=0, runs_dir=tiny_plan["runs"],
                              reference=False)  # fmt: skip
        for metric in ("SEE3_avg", "EPE_avg", "n_images"):
            assert read[metric] == direct[metric]
        a, b = read[PER_IMAGE], direct[PER_IMAGE]
        pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True),
                                      check_dtype=False, check_like=True)  # fmt: skip
    other = next(r for r in rows("table1") if r.preset == "unet-bimodal-random")
    assert committed.reference_evaluation(other, profile="tiny", seed=0) is None  # not committed
    row = next(r for r in rows("table4") if r.preset == "psm-original")
    assert committed.reference_evaluation(row, profile="tiny", seed=0,
                                          overrides={"optim.lr": 0.5}) is None  # fmt: skip
    log = committed.train_log("psm-original", 0, profile="tiny")
    assert list(log["step"]) == list(range(1, 21))


@pytest.mark.slow
def test_spot_check_retrains_a_shard_bit_for_bit(tiny_plan, tmp_path):
    result = spot_check.spot_check("tiny", "psm-original/seed0", runs_dir=tmp_path,
                                   log=lambda *_: None)  # fmt: skip
    assert result["total"] > 100 and result["identical"] == result["total"]
    line = spot_check.spot_check_line(result)
    assert line.startswith("shard psm-original seed 0 retrained here: ")
    assert line.endswith(f"{result['total']} of {result['total']} numbers identical to the "
                         "committed shard")  # fmt: skip
    moved = {**result, "identical": result["total"] - 1, "differ": ["x/EPE: 1.0 vs 2.0"]}
    assert "DIFFERENT: x/EPE: 1.0 vs 2.0" in spot_check.spot_check_line(moved)


@pytest.mark.slow
def test_acceptance_refuses_shards_from_elsewhere(tiny_plan):
    good = committed.load("tiny", "psm-original/seed0")
    assert acceptance.acceptance(good, profile="tiny") == []
    env = {**good["environment"], "threads": 2, "cpu_capability": "AVX512"}
    problems = acceptance.acceptance({**good, "environment": env}, profile="tiny")
    assert any("2 threads" in p for p in problems) and any("AVX512" in p for p in problems)
    problems = acceptance.acceptance({**good, "path_hash": "f" * 16}, profile="tiny")
    assert any("neither the freeze's" in p for p in problems)
    evals = dict(good["evaluations"])
    key = next(iter(evals))
    evals[key] = {**evals[key], "metrics": {**evals[key]["metrics"], "n_images": 3}}
    if key.startswith("test/"):
        problems = acceptance.acceptance({**good, "evaluations": evals}, profile="tiny")
        assert any("3 test pairs, the plan 4" in p for p in problems)
    assert acceptance.acceptance({**good, "name": "x/seed9"}, profile="tiny") == [
        "x/seed9 is not a shard of the plan"
    ]
    with pytest.raises(shard_format.ShardError, match="not accepted"):
        acceptance.add_shard("tiny", {**good, "path_hash": "f" * 16})


@pytest.mark.slow
def test_a_changed_shard_fails_its_check_when_read(tiny_plan, tmp_path):
    folder = tiny_plan["root"] / "tiny" / "shards"
    path = folder / "psm-original" / "seed0.json.gz"
    keep = tmp_path / "keep.gz"
    shutil.copy2(path, keep)
    try:
        shard = shard_format.read_shard(path)
        shard["evaluations"]["test/none/gt/first4"]["metrics"]["EPE_avg"] = 0.0
        path.write_bytes(shard_format.shard_bytes(shard))
        committed._load.cache_clear()
        with pytest.raises(shard_format.ShardError, match=r"seed0.json.gz fails its sha256"):
            committed.load("tiny", "psm-original/seed0")
    finally:
        shutil.copy2(keep, path)
        committed._load.cache_clear()


@pytest.mark.slow
def test_hydrate_writes_finished_runs_with_the_shards_weights(tiny_plan, tmp_path):
    written = shards.hydrate("tiny", runs_dir=tmp_path, log=lambda *_: None)
    names = sorted(p.name.rsplit("-tiny-", 1)[0] for p in written)
    assert names == ["psm-bimodal-dda10", "psm-original"]  # seed 0 of the figure presets
    run = experiments.run("psm-original", "tiny", runs_dir=tmp_path, evaluate=False,
                          progress=False)  # fmt: skip
    assert run.dir in written  # found finished: no training
    trained = experiments.run("psm-original", "tiny", runs_dir=tiny_plan["runs"],
                              evaluate=False, progress=False)  # fmt: skip
    a, b = run.load_model().state_dict(), trained.load_model().state_dict()
    assert all(torch.equal(a[k], b[k]) for k in b)
    assert shards.hydrate("tiny", runs_dir=tmp_path, log=lambda *_: None) == []  # idempotent


@pytest.mark.slow
def test_the_plan_cannot_change_after_its_freeze(tiny_plan):
    specs = shards.plan_specs(profile="tiny", seeds=[0], runs_dir=tiny_plan["runs"])
    assert shards.check_plan("tiny", specs)["seeds"] == [0]
    with pytest.raises(shard_format.ShardError, match="cannot change after its freeze"):
        shards.check_plan("tiny", specs[:-1])
    lines = reproduce.cluster_lines("tiny", runs_dir=tiny_plan["runs"])
    assert len(lines) == 22 and all(
        line.startswith("smdnets reproduce --profile tiny") for line in lines
    )
    assert reproduce.status_lines("tiny")[0] == "2 of 24 shards of the tiny plan committed"


def test_no_plan_means_no_reference(monkeypatch, tmp_path):
    monkeypatch.setenv(committed.RESULTS_ENV, str(tmp_path))
    assert committed.plan("tiny") is None and committed.progress("tiny") == (0, 0)
    assert committed.interim("tiny") == "" and committed.label("held", "tiny") == "held"
    assert "no frozen reference plan" in plan_page.plan_markdown("tiny")
    monkeypatch.setenv(shard_format.SHARDS_ENV, "off")
    assert not shard_format.shards_enabled()


def test_the_committed_cpu_plan_is_what_the_code_plans(monkeypatch):
    """After the freeze no change may alter the cpu plan: its shards, their evaluations and
    train hashes as this code makes them, and the sizes the plan fixed."""
    monkeypatch.delenv(committed.RESULTS_ENV, raising=False)
    frozen = json.loads((Path(__file__).resolve().parents[1] / "book" / "results" / "cpu" /
                         "plan.json").read_text())  # fmt: skip
    assert frozen["seeds"] == list(range(8)) and frozen["test_pairs"] == {"test": 190, "ood": 190}
    assert len(frozen["shards"]) == 192
    specs = shards.plan_specs(profile="cpu", seeds=frozen["seeds"])
    shards.check_plan("cpu", specs, check_hash=False)


#: The cheapest shards of the cpu plan (U-Net trainings, about 3 min on one thread).
CHEAP = ("unet-bimodal-random/seed0", "unet-disparity-random/seed0", "unet-unimodal-random/seed0")


@pytest.mark.slow
def test_a_committed_cpu_shard_retrains_bit_for_bit_with_this_code(tmp_path, monkeypatch):
    """After the freeze, a change that moves a committed number is a defect: the cheapest
    committed cpu shard, retrained from scratch here with this checkout's code (in an empty run
    store, on the reference numerics), has every number of the committed one."""
    monkeypatch.delenv(committed.RESULTS_ENV, raising=False)
    if numerics_tag():
        pytest.skip(f"this machine cannot run the reference numerics ({numerics_tag()})")
    have = committed.manifest("cpu")
    name = next((n for n in CHEAP if f"{n}.json.gz" in have), None)
    assert name is not None, f"none of {CHEAP} is committed in book/results/cpu/shards/"
    result = spot_check.spot_check("cpu", name, runs_dir=tmp_path / "runs", log=print)
    assert result["identical"] == result["total"] > 0, spot_check.spot_check_line(result)


def test_the_committed_shards_reproduce_the_pilot_build(monkeypatch):
    """The pilot build (another machine, two days before the shards) trained seeds 0-2 on 40
    test pairs; the committed shards of those seeds hold the same pairs first, so every pilot
    number their shards cover is reproduced to the last bit (the status page shows the count)."""
    monkeypatch.delenv(committed.RESULTS_ENV, raising=False)
    pilot = Path(__file__).resolve().parents[1] / "book" / "results" / "cpu" / "pilot" / "rows.csv"
    result = plan_page.pilot_agreement("cpu", pd.read_csv(pilot))
    assert result["total"] >= 408  # seed 0 is complete: every one of its 408 numbers
    assert result["identical"] == result["total"], result["differ"]


@pytest.mark.slow
def test_the_plan_runs_as_a_dask_graph_with_its_dependencies(tmp_path, monkeypatch):
    """The missing shards as a Dask graph on the local processes scheduler: each task writes
    its shard (the manifest serialized across processes), a KITTI fine-tuning runs after its
    parent, and the shards are those the project's own pool makes."""
    from smdnets.paper.reference import cluster

    monkeypatch.setenv(committed.RESULTS_ENV, str(tmp_path / "results"))
    runs = tmp_path / "runs"
    freeze(profile="tiny", seeds=[0], test_pairs={"test": 4, "ood": 4},
           sizing={"note": "test"}, runs_dir=runs, require_clean=False)  # fmt: skip
    presets = ["psm-original", "psm-original-kitti-ft", "unet-bimodal-random"]
    tasks = cluster.shard_graph(profile="tiny", presets=presets, runs_dir=runs)
    assert sorted(tasks) == sorted(f"{p}/seed0" for p in presets)
    deps = tasks["psm-original-kitti-ft/seed0"].dask.dependencies
    parent_key = tasks["psm-original/seed0"].key
    assert any(parent_key in d for d in deps.values())  # the fine-tuning waits for its parent
    written = cluster.run_graph(tasks, scheduler="processes", workers=2)
    assert sorted(written) == sorted(tasks)
    assert committed.progress("tiny") == (3, 24)
    made = {n: committed.load("tiny", n)["made"]["date"] for n in written}
    assert made["psm-original-kitti-ft/seed0"] >= made["psm-original/seed0"]
    assert cluster.shard_graph(profile="tiny", presets=presets, runs_dir=runs) == {}  # all done
    # the same shard from the project's own pool, in a store of its own: the same numbers
    pool = tmp_path / "pool"
    result = spot_check.spot_check("tiny", "unet-bimodal-random/seed0", runs_dir=pool,
                                   log=lambda *_: None)  # fmt: skip
    assert result["identical"] == result["total"] > 0
