"""fit(): determinism, bit-identical resume (also after SIGKILL), idempotence, objectives."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from smdnets.data import collate
from smdnets.engine import checkpoint as ck
from smdnets.engine import session as session_mod
from smdnets.engine import train as train_mod
from smdnets.engine.builders import build_loss, build_model
from smdnets.engine.config import get_preset, override
from smdnets.engine.train import fit
from smdnets.engine.training_data import ResumableSampler, build_dataset

ROOT = Path(__file__).resolve().parents[1]
PRESET = "psm-bimodal-dda10"  # the paper's model (tiny width); other presets: test_objectives


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One intra-op thread: on a shared 2-core machine two OpenMP threads per process are
    several times slower (oversubscription), and determinism only needs a fixed count."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("data") / "synthetic-tiny")


def tiny(data_root, preset=PRESET, **changes):
    base = {"data.root": data_root, "optim.steps": 6, "optim.ckpt_every": 2,
            "optim.log_every": 1, "optim.milestones": (4,)}  # fmt: skip
    return override(get_preset(preset, "tiny"), {**base, **changes})


def weights(run_dir):
    return ck.load_checkpoint(Path(run_dir) / "checkpoint.pt")["model"]


def assert_same_weights(a, b):
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def losses(run_dir):
    with open(Path(run_dir) / "train_log.csv", newline="") as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


def test_sampler_is_a_seeded_permutation_stream_split_over_ranks():
    s = ResumableSampler(5, batch_size=4, seed=3)
    keys = [k for _, k in zip(range(20), s)]
    assert [d for _, d in keys] == list(range(20))
    for e in range(4):  # each epoch of 5 draws is a permutation
        assert sorted(i for i, d in keys if d // 5 == e) == list(range(5))
    resumed = ResumableSampler(5, batch_size=4, seed=3, start_step=2)
    assert [k for _, k in zip(range(12), resumed)] == keys[8:20]
    ranks = [ResumableSampler(5, batch_size=4, seed=3, rank=r, world_size=2) for r in (0, 1)]
    streams = [[k for _, k in zip(range(10), r)] for r in ranks]
    merged = [k for step in range(5) for r in (0, 1) for k in streams[r][2 * step : 2 * step + 2]]
    assert merged == keys[:20]
    other = ResumableSampler(5, batch_size=4, seed=4)
    assert [i for (i, _), _ in zip(other, range(20))] != [i for i, _ in keys]


def test_training_items_depend_only_on_seed_and_draw(data_root):
    cfg = tiny(data_root, "psm-bimodal-dda10")
    ds = build_dataset(cfg, train=True)
    a = ds[(1, 7)]
    ds[(0, 3)], ds[(2, 8)]  # other draws in between change nothing
    b = ds[(1, 7)]
    assert torch.equal(a.left, b.left) and torch.equal(a.coords, b.coords)
    assert a.coords.shape == (cfg.sampling.n_points, 2) and a.left.shape[-2:] == cfg.data.crop
    assert not torch.equal(ds[(1, 8)].coords, a.coords)


@pytest.mark.parametrize(
    "preset", ["psm-bimodal-dda10", "psm-original", "psm-ce-sm", "hsm-active-unimodal-random",
               "unet-mono-disparity-random", "unet-disparity-random", "hsm-original",
               "psm-bimodal-dda10-lowres-gt"],
)  # fmt: skip
def test_objectives_give_finite_losses_and_gradients(data_root, preset):
    cfg = tiny(data_root, preset)
    if cfg.model.mode != "binocular":  # other variants need their own synthetic root
        cfg = override(cfg, {"data.root": f"{data_root}-{cfg.model.mode}"})
    torch.manual_seed(0)
    model, objective = build_model(cfg), build_loss(cfg)
    ds = build_dataset(cfg, train=True)
    batch = collate([ds[(0, 0)], ds[(1, 1)]])
    loss = objective(model, batch)
    loss.backward()
    assert torch.isfinite(loss) and loss.ndim == 0
    grads = [p.grad for p in model.backbone.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_fit_resume_is_bit_identical_and_finished_run_is_a_no_op(tmp_path, data_root):
    cfg = tiny(data_root)
    states = []  # fit's one decision, as smdnets train reports it
    ref = fit(cfg, tmp_path / "ref", progress=False, on_state=states.append)
    assert ref["finished"] and ref["step"] == 6
    part = fit(cfg, tmp_path / "resumed", progress=False, max_steps=3, on_state=states.append)
    assert not part["finished"] and part["step"] == 3
    fit(cfg, tmp_path / "resumed", progress=False, on_state=states.append)
    assert states == ["new", "new", "resume"]
    assert_same_weights(weights(tmp_path / "ref"), weights(tmp_path / "resumed"))
    assert losses(tmp_path / "ref") == losses(tmp_path / "resumed")
    assert [s for s, _ in losses(tmp_path / "ref")] == list(range(1, 7))
    # idempotent: a finished run does not train again
    stamp = (tmp_path / "ref" / "checkpoint.pt").stat().st_mtime_ns
    again = fit(cfg, tmp_path / "ref", progress=False, on_state=states.append)
    assert states[-1] == "cached"
    assert again == ref and (tmp_path / "ref" / "checkpoint.pt").stat().st_mtime_ns == stamp
    # same seed in a fresh directory: the same weights (determinism)
    with pytest.raises(ValueError, match="another config"):
        fit(override(cfg, {"sampling.n_points": 128}), tmp_path / "ref", progress=False)


def test_interrupted_checkpoint_write_resumes_from_the_previous_one(
    tmp_path, data_root, monkeypatch
):
    cfg = tiny(data_root)
    fit(cfg, tmp_path / "ref", progress=False)
    real, calls = session_mod.save_checkpoint, []

    def crash_on_second(path, state):
        calls.append(state["step"])
        if len(calls) == 2:  # die in the middle of writing the step-4 checkpoint
            with open(Path(path).with_name(".checkpoint.pt.partial.tmp"), "wb") as f:
                f.write(b"PK partial")
            raise KeyboardInterrupt
        return real(path, state)

    monkeypatch.setattr(session_mod, "save_checkpoint", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        fit(cfg, tmp_path / "run", progress=False)
    monkeypatch.undo()
    assert ck.load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 2
    fit(cfg, tmp_path / "run", progress=False)
    assert_same_weights(weights(tmp_path / "ref"), weights(tmp_path / "run"))
    assert losses(tmp_path / "ref") == losses(tmp_path / "run")


def _train_cmd(store, data_root, steps):
    """``smdnets train`` as a user types it; the run lands in the store ``store``."""
    return [sys.executable, "-m", "smdnets", "train", "--preset", PRESET, "--profile", "tiny",
            "--runs-dir", str(store), "--no-eval", "--quiet", "--set", f"data.root={data_root}",
            f"optim.steps={steps}", "optim.ckpt_every=2", "optim.log_every=1",
            "optim.milestones=4"]  # fmt: skip


def _only_run(store) -> Path:
    (run_dir,) = [p for p in Path(store).iterdir() if p.is_dir()]
    return run_dir


@pytest.mark.slow
def test_sigkill_and_resume_reach_the_same_weights(tmp_path, data_root):
    steps = 20  # long enough that the second kill lands before the run ends
    pythonpath = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "PYTHONPATH": pythonpath, "OMP_NUM_THREADS": "1"}
    subprocess.run(_train_cmd(tmp_path / "ref", data_root, steps), env=env, check=True,
                   capture_output=True, timeout=600)  # fmt: skip
    ref = _only_run(tmp_path / "ref")
    store = tmp_path / "killed"
    run_dir = store / ref.name  # same config, same run-store key
    for kill_after in (1, 2):  # kill twice, after the first and after a later checkpoint
        proc = subprocess.Popen(_train_cmd(store, data_root, steps), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        ckpt, deadline, seen = run_dir / "checkpoint.pt", time.time() + 300, 0
        last = None
        while time.time() < deadline and proc.poll() is None:
            if ckpt.is_file() and ckpt.stat().st_mtime_ns != last:
                last, seen = ckpt.stat().st_mtime_ns, seen + 1
                if seen >= kill_after:
                    break
            time.sleep(0.05)
        assert proc.poll() is None, "training finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert ck.load_checkpoint(ckpt)["step"] < steps
    subprocess.run(_train_cmd(store, data_root, steps), env=env, check=True,
                   capture_output=True, timeout=600)  # fmt: skip
    assert_same_weights(weights(ref), weights(run_dir))
    assert losses(ref) == losses(run_dir)


def test_cpu_amp_trains_the_backbone_in_bfloat16(tmp_path, data_root, monkeypatch):
    from smdnets.engine import runtime

    seen = []
    real = runtime.autocast_context

    def spy(*args, **kw):
        ctx, dtype = real(*args, **kw)
        seen.append(dtype)
        return ctx, dtype

    monkeypatch.setattr(train_mod, "autocast_context", spy)
    cfg = tiny(data_root, **{"optim.steps": 2, "optim.milestones": (1,)})
    ref = fit(cfg, tmp_path / "fp32", progress=False)
    low = fit(override(cfg, {"optim.cpu_amp": True}), tmp_path / "bf16", progress=False)
    assert seen == [None, torch.bfloat16]
    assert ref["amp_dtype"] is None and low["amp_dtype"] == "torch.bfloat16"
    (_, l32), (_, l16) = losses(tmp_path / "fp32")[0], losses(tmp_path / "bf16")[0]
    # the same first batch and weights: the losses differ by bfloat16 rounding only
    assert l32 != l16 and abs(l32 - l16) < 0.05 * abs(l32)
    assert all(torch.isfinite(w).all() for w in weights(tmp_path / "bf16").values())


def test_a_training_session_holds_the_state_a_checkpoint_saves(tmp_path):
    from smdnets.engine.config import NON_RESULT_KEYS, to_dict

    cfg = get_preset(PRESET, "tiny")
    session = session_mod.TrainingSession(config=cfg, config_dict=to_dict(cfg), run_dir=tmp_path,
                                        train_hash="abc", rank=0, world=1,
                                        device=torch.device("cpu"), step=4, loss_sum=1.5,
                                        loss_count=2)  # fmt: skip
    assert session.is_main and session.ckpt_path == tmp_path / "checkpoint.pt"
    assert session.log_path == tmp_path / "train_log.csv"
    model = torch.nn.Linear(2, 1)
    optimizer = torch.optim.Adam(model.parameters())
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[2])
    state = session.checkpoint(model, optimizer, scheduler, ["rng"], 12.5)
    # the checkpoint format: these keys in this order, the config serialized once
    assert list(state) == ["model", "optimizer", "scheduler", "step", "elapsed", "acc", "config",
                           "rng"]  # fmt: skip
    assert (state["step"], state["elapsed"], state["acc"]) == (4, 12.5, [1.5, 2])
    assert state["config"] is session.config_dict and state["rng"] == ["rng"]
    # the keys a resume must share: every trained key but the one NON_RESULT_KEYS list
    keys = session_mod._train_keys(session.config_dict)
    assert not set(keys) & set(NON_RESULT_KEYS) and "optim.lr" in keys
    trained = {f"{s}.{k}" for s in ("model", "data", "sampling", "optim") for k in to_dict(cfg)[s]}
    assert set(keys) == trained - set(NON_RESULT_KEYS)


def test_run_state_is_the_one_finished_run_check(tmp_path):
    from smdnets.engine.session import run_state

    assert run_state(tmp_path, "abc") == ("new", None)
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    assert run_state(tmp_path, "abc") == ("resume", None)  # no summary
    (tmp_path / "summary.json").write_text('{"finished": tr')
    assert run_state(tmp_path, "abc") == ("resume", None)  # unreadable summary
    for finished, train_hash, state in ((False, "abc", "resume"), (True, "abc", "cached"),
                                        (True, "xyz", "resume")):  # fmt: skip
        summary = {"finished": finished, "train_hash": train_hash}
        (tmp_path / "summary.json").write_text(json.dumps(summary))
        assert run_state(tmp_path, "abc") == (state, summary)


def test_tensorboard_logs_the_training_curve_and_changes_no_result(tmp_path):
    """optim.tensorboard=true writes loss, lr, gradient norm and step time per logging
    interval (read back from the event file), the same losses as train_log.csv; the run key
    and every number stay those of the run without it."""
    pytest.importorskip("tensorboard", reason="the optional tensorboard package")
    import numpy as np
    import pandas as pd
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from smdnets.engine import experiments
    from smdnets.engine.config import config_hash

    changes = {"optim.steps": 6, "optim.log_every": 2, "optim.ckpt_every": 3}
    plain = experiments.resolve("unet-bimodal-random", "tiny", changes)
    board = experiments.resolve(
        "unet-bimodal-random", "tiny", {**changes, "optim.tensorboard": True}
    )
    assert config_hash(board, scope="train") == config_hash(plain, scope="train")
    a = experiments.run(plain, runs_dir=tmp_path / "a", evaluate=False, progress=False)
    b = experiments.run(board, runs_dir=tmp_path / "b", evaluate=False, progress=False)
    events = EventAccumulator(str(b.dir / "tensorboard"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/loss", "train/lr", "train/grad_norm", "train/seconds_per_step"} <= tags
    losses = [(e.step, e.value) for e in events.Scalars("train/loss")]
    log = b.train_log
    assert [s for s, _ in losses] == list(log["step"]) == [2, 4, 6]
    np.testing.assert_allclose([v for _, v in losses], log["loss"], rtol=1e-6)  # float32 events
    assert all(e.value > 0 for e in events.Scalars("train/seconds_per_step"))
    pd.testing.assert_series_equal(a.train_log["loss"], log["loss"])  # nothing else changed
    assert not (a.dir / "tensorboard").exists()
