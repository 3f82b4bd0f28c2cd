"""Smoke tests of the benchmark runner: tables and CSV columns, never timings."""

import json
from pathlib import Path

import pandas as pd
import pytest

from smdnets.bench.model import ConvCatReference
from smdnets.bench.predict_isa import COMBINATIONS, kitti_sample_pair, predict_command
from smdnets.bench.runner import BENCHMARKS, interleave, run_benchmarks, summarize, time_calls


def test_head_benchmark_writes_csv_with_expected_columns(tmp_path):
    out = run_benchmarks(quick=True, only=["head"], out_dir=tmp_path, smoke=True, verbose=False)
    df = pd.read_csv(tmp_path / "head.csv")
    expected = {
        "impl", "pass", "points", "median_s", "min_s", "points_per_s", "gflops",
        "frac_of_matmul", "ratio_ref_over_smd", "max_abs_diff", "flops_per_point",
    }  # fmt: skip
    assert expected <= set(df.columns)
    assert list(out) == ["head"]
    assert set(df["pass"]) >= {"fwd", "fwd+bwd"}
    assert len(df) == 5  # matmul + 2 impls x 2 passes
    # the reference formulation computes the same function (agreement column, not a timing)
    assert (df["max_abs_diff"].dropna() < 1e-4).all()
    assert (df["median_s"] > 0).all()
    info = json.loads((tmp_path / "machine.json").read_text())
    assert {"date", "cpu", "torch_threads", "mode"} <= set(info)
    assert (tmp_path / "head.txt").read_text().strip()


def test_unknown_benchmark_name_lists_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="valid names"):
        run_benchmarks(quick=True, only=["nope"], out_dir=tmp_path)
    assert set(BENCHMARKS) == {
        "head",
        "predict",
        "train_gt",
        "sampling",
        "data",
        "e2e",
        "backbones",
        "kernels",
        "train_profile",
        "full_predict",
        "full_train",
        "precision",
        "predict_isa",
    }


def test_timing_helpers_count_calls():
    calls = []
    times = time_calls(lambda: calls.append(1), repeats=3, warmup=2)
    assert len(times) == 3 and len(calls) == 5
    res = interleave({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, 2)
    assert set(res) == {"a", "b"} and all(len(v) == 2 for v in res.values())
    assert calls[-4:] == ["a", "b", "a", "b"]  # interleaved rounds
    s = summarize([3.0, 1.0, 2.0])
    assert s == {"median_s": 2.0, "min_s": 1.0, "repeats": 3}


def test_conv_reference_matches_head():
    import torch

    from smdnets.head import SMDHead

    torch.manual_seed(0)
    head = SMDHead(7, hidden=(16, 8))
    x = torch.randn(2, 11, 7)
    ref = ConvCatReference(head)(x.transpose(1, 2)).transpose(1, 2)
    torch.testing.assert_close(ref, head.raw(x), atol=1e-6, rtol=1e-6)


def test_kernels_benchmark_rows_columns_and_agreement(tmp_path):
    run_benchmarks(quick=True, only=["kernels"], out_dir=tmp_path, smoke=True, verbose=False)
    df = pd.read_csv(tmp_path / "kernels.csv")
    expected = {"name", "variant", "seconds", "ratio_vs_official", "ratio_vs_previous", "target",
                "target_met", "max_abs_diff_vs_previous", "check"}  # fmt: skip
    assert expected <= set(df.columns)
    # 5 kernels x (official, previous, new), and epe + bad's four separate calls
    assert len(df) == 16
    extra = "new, 4 calls (epe + 3x bad)"
    assert set(df["variant"]) == {"official", "previous", "new", extra}
    assert df.loc[df["variant"] == extra, "max_abs_diff_vs_previous"].item() < 1e-4
    new = df[df["variant"] == "new"]
    assert new["target"].notna().all() and (df["seconds"] > 0).all()
    # values, not timings: the rewrite agrees with the previous code, the entropy stays accurate
    assert (new["max_abs_diff_vs_previous"].fillna(0) < 1e-4).all()
    ent = df[df["name"].str.startswith("entropy")].set_index("variant")["max_err_vs_fine_nats"]
    assert ent["new"] <= 1e-4 and ent["official"] > ent["new"]


def test_train_profile_benchmark_smoke(tmp_path, monkeypatch):
    """One SMD preset, this tree only: the component columns add up to the profiled step."""
    monkeypatch.delenv("SMDNETS_BENCH_BASELINE", raising=False)
    run_benchmarks(quick=True, only=["train_profile"], out_dir=tmp_path, smoke=True,
                   threads=1, verbose=False)  # fmt: skip
    df = pd.read_csv(tmp_path / "train_profile.csv")
    parts = ["conv_fwd", "conv_bwd", "head_matmul", "batch_norm", "optimizer", "batch", "other"]
    assert list(df["impl"]) == ["new"] and list(df["preset"]) == ["psm-bimodal-dda10"]
    assert (df["step_ms"] > 0).all() and (df["conv_bwd"] > 0).all()
    assert (df["batch"] > 0).all() and (df["head_matmul"] > 0).all()
    assert (df[parts] >= 0).all().all()


def test_precision_benchmark_compares_the_shipped_model(tmp_path):
    run_benchmarks(quick=True, only=["precision"], out_dir=tmp_path, smoke=True, threads=1,
                   verbose=False)  # fmt: skip
    df = pd.read_csv(tmp_path / "precision.csv").set_index("metric")
    assert {"EPE_avg", "SEE3_avg", "disparity px (per pixel)", "mu1, mu2 px (per pixel)"} <= set(
        df.index
    )
    epe = df.loc["EPE_avg"]
    assert epe["images"] == 2
    # a trained model: bfloat16 moves the EPE by far less than 1 % and the modes by < 1 px
    assert abs(epe["rel_diff_pct"]) < 1.0
    assert 0 < df.loc["mu1, mu2 px (per pixel)", "max_abs_diff_per_image"] < 1.0


@pytest.mark.slow
def test_full_width_benchmarks_smoke(tmp_path):
    run_benchmarks(quick=True, only=["full_predict", "full_train"], out_dir=tmp_path, smoke=True,
                   threads=1, verbose=False)  # fmt: skip
    pred = pd.read_csv(tmp_path / "full_predict.csv")
    assert list(pred["impl"]) == ["SMDNet.predict (chunk_bytes default)",
                                  "SMDNet.predict(precision='bfloat16')"]  # fmt: skip
    assert pred["finite"].all() and pred["official_s"].isna().all()  # not the official size
    assert pred["max_abs_diff_px"].isna().tolist() == [True, False]
    # the bfloat16 rows use chunks of bfloat16 activations: twice the points of float32
    assert pred["chunk"].iloc[1] >= 2 * pred["chunk"].iloc[0] - 256
    train = pd.read_csv(tmp_path / "full_train.csv")
    assert len(train) == 2 and train["loss"].notna().all()
    assert train["impl"].iloc[1].startswith("same step, optim.cpu_amp=true")


@pytest.mark.slow
def test_predict_isa_benchmark_times_the_real_command(tmp_path):
    run_benchmarks(quick=True, only=["predict_isa"], out_dir=tmp_path, smoke=True, threads=1)
    df = pd.read_csv(tmp_path / "predict_isa.csv")
    assert list(zip(df.precision, df.kernels)) == list(COMBINATIONS)
    assert (df.runs == 1).all() and (df.min_s <= df.median_s).all() and (df.median_s > 0).all()
    pinned = df[df.kernels == "avx2"]
    assert set(pinned.cpu_capability) == {"AVX2"}  # the pin reaches the child
    # the ratio column is the within-run ratio of the same precision's medians
    f32 = df[df.precision == "float32"].set_index("kernels").median_s
    row = df[(df.precision == "float32") & (df.kernels == "native")].iloc[0]
    assert row.speedup_vs_avx2 == pytest.approx(f32["avx2"] / f32["native"])
    assert "native bfloat16 on this CPU" in (tmp_path / "predict_isa.txt").read_text()


def test_predict_isa_command_is_the_cli_and_children_pick_their_kernels():
    left, right = kitti_sample_pair()
    cmd = predict_command(left, right, Path("/o"), scale=2.0, precision="bfloat16")
    assert cmd[1:4] == ["-m", "smdnets", "predict"]
    assert cmd[cmd.index("--precision") + 1] == "bfloat16" and cmd[cmd.index("--scale") + 1] == "2"
    with pytest.raises(FileNotFoundError, match="source checkout"):
        kitti_sample_pair("999999_10")
