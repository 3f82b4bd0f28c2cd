"""The preset tables: the three profiles and the paper's rows (EDM2 style).

A preset (a paper row, e.g. ``psm-bimodal-dda10`` = Table 2's DDA rho=10 row) is the few keys in
which the row differs from its profile's defaults (:data:`PROFILES`: ``tiny``, ``cpu``,
``paper``). Profiles set the scale (model widths, crops, points, steps); presets set what a
paper row varies (backbone, output, sampling, GT resolution, baseline method, fine-tuning).
:func:`smdnets.engine.config.get_preset` builds the config of a preset in a profile. This module
is plain data; the head outputs come from :data:`smdnets.head.OUTPUT_DIMS`.
"""

from __future__ import annotations

from typing import Any

from smdnets.head import OUTPUT_DIMS

__all__ = [
    "KITTI_FT",
    "PAPER_STEPS_PER_EPOCH",
    "PRESETS",
    "PROFILES",
    "baseline_row",
    "list_presets",
    "smd_row",
]

#: Paper recipe (Sec. 4 of the paper): UnrealStereo4K has 7720 training pairs; at batch 4 an epoch
#: is ceil(7720 / 4) = 1930 steps, so 200 epochs = 386,000 steps and the lr drops (x0.1) at epochs
#: 150 and 175 = fractions 0.75 and 0.875 (steps 289,500 and 337,750).
PAPER_STEPS_PER_EPOCH = 1930

# fmt: off
PROFILES: dict[str, dict[str, Any]] = {
    # Seconds on 2 CPU cores: CI, nbval; the numbers are noise. max_disp 64 (not less): HSM
    # needs a multiple of 64.
    "tiny": {
        "model.width": "tiny", "model.max_disp": 64, "model.head_hidden": (64, 32),
        "data.dataset": "synthetic", "data.crop": (32, 64), "sampling.n_points": 256,
        "optim.batch_size": 2, "optim.steps": 20, "optim.log_every": 1, "optim.ckpt_every": 10,
        "eval.max_images": 4, "eval.chunk": 16384,
    },
    # The book build on CPU: 1000 steps keep the 21 rows of Tables 1-4 near an hour per seed on
    # 2 cores. lr 1e-3, not the paper's 1e-4: at 1e-4 these 1000 steps leave the tiny PSMNet
    # undertrained and every head at the same error. Why this recipe and what else was tried:
    # the book's intro ("Profiles") and its notes page.
    "cpu": {
        "model.width": "tiny", "model.max_disp": 64, "model.head_hidden": (256, 128, 64),
        "data.dataset": "synthetic", "data.crop": (64, 128), "sampling.n_points": 2048,
        "optim.lr": 1e-3, "optim.batch_size": 4, "optim.steps": 1000, "optim.log_every": 10,
        "optim.ckpt_every": 250,
    },
    # The published recipe on a GPU: 2048x1536 GT crops = 512x384 input (x4), N = 50,000.
    "paper": {
        "model.width": "full", "model.max_disp": 256, "model.head_hidden": (1024, 512, 256, 128),
        "data.dataset": "unrealstereo4k", "data.crop": (384, 512), "data.input_scale": 0.25,
        "sampling.n_points": 50_000,
        "optim.batch_size": 4, "optim.steps": 200 * PAPER_STEPS_PER_EPOCH,
        "optim.milestones": (0.75, 0.875), "optim.num_workers": 8, "optim.log_every": 100,
        "optim.ckpt_every": 5000,
    },
}

#: KITTI 2015 fine-tuning per profile (160 training pairs, sparse GT at input resolution, no
#: right GT so no left-right swap, random sampling as in Sec. 4.4). The paper's supplement holds
#: the exact schedule; ours is ASSUMED: 300 epochs of 40 steps, lr x0.1 after 200 epochs,
#: PSMNet's 256x512 crops, 8192 points (a KITTI crop has ~20k valid GT pixels). tiny/cpu read
#: KITTI at input_scale 0.25 (94x310 input, GT x4, disparities < max_disp 64); data.root must
#: point to a KITTI 2015 copy (the default store holds none).
KITTI_FT: dict[str, dict[str, Any]] = {
    "tiny": {"data.crop": (32, 64), "data.input_scale": 0.25, "sampling.n_points": 64,
             "optim.steps": 10},
    "cpu": {"data.crop": (64, 128), "data.input_scale": 0.25, "sampling.n_points": 512,
            "optim.steps": 300, "optim.milestones": (200,)},
    "paper": {"data.crop": (256, 512), "data.input_scale": 1.0, "sampling.n_points": 8192,
              "optim.steps": 300 * 40,
              "optim.milestones": (200 * 40,), "optim.num_workers": 4, "optim.ckpt_every": 1000},
}

_MODE: dict[str, dict[str, Any]] = {
    "binocular": {},
    "monocular": {"model.mode": "monocular", "data.flip": False},
    # Active: grey image + fixed reference pattern; flips or colour jitter would break the pattern.
    "active": {"model.mode": "active", "data.flip": False,
               "data.vflip": False, "data.augment": False},
}


def smd_row(backbone: str, output: str, sampling: str, mode: str = "binocular", **extra: Any):
    """The keys of an SMD row: ``sampling`` is ``random`` or ``dda<rho>``, ``mode`` the input."""
    method, rho = ("dda", int(sampling[3:])) if sampling.startswith("dda") else ("random", 10)
    return {"model.backbone": backbone, "model.output": output, "sampling.method": method,
            "sampling.rho": rho, **_MODE[mode], **extra}


def baseline_row(backbone: str, method: str, postprocess: str = "none"):
    """The keys of a baseline row: the backbone's own output (``original``) or ``ce``."""
    return {"model.backbone": backbone, "model.method": method, "model.output": "disparity",
            "eval.postprocess": postprocess}


#: Table 2's DDA band widths (px), the one place they are set: its presets
#: (``psm-bimodal-dda<rho>``), its rows (:data:`smdnets.paper.tables.synthetic.TABLE_ROWS`) and the
#: checks of its claims (:func:`smdnets.paper.tables.claims.claims_table2`) all follow from it.
TABLE2_RHOS = (0, 10, 20)

#: Preset table: name -> the keys in which the paper row differs from the profile defaults.
#: BF / SM rows differ from ``*-original`` only in ``eval`` (same ``config_hash(scope="train")``).
PRESETS: dict[str, dict[str, Any]] = {
    # Table 1 (random sampling): output representation x backbone / mode.
    **{f"unet-{o}-random": smd_row("unet", o, "random") for o in OUTPUT_DIMS},
    **{f"psm-{o}-random": smd_row("psm", o, "random") for o in OUTPUT_DIMS},
    **{f"unet-mono-{o}-random": smd_row("unet", o, "random", "monocular") for o in OUTPUT_DIMS},
    **{f"hsm-active-{o}-random": smd_row("hsm", o, "random", "active") for o in OUTPUT_DIMS},
    # Table 2: DDA with each rho of TABLE2_RHOS (psm-bimodal-random is the "Random" row).
    **{f"psm-bimodal-dda{r}": smd_row("psm", "bimodal", f"dda{r}") for r in TABLE2_RHOS},
    # Table 3: supervision with the GT at input resolution (vs psm-bimodal-dda10 at 4x).
    "psm-bimodal-dda10-lowres-gt": smd_row("psm", "bimodal", "dda10",
                                           **{"data.gt_resolution": "low"}),
    # Table 4: the backbones' own outputs, + BF / SM post-processing, CE + SM, and ours.
    **{f"{b}-original{p}": baseline_row(b, "original", p[1:] or "none")
       for b in ("psm", "hsm") for p in ("", "-bf", "-sm")},
    "psm-ce-sm": baseline_row("psm", "ce", "sm"),
    "hsm-ce-sm": baseline_row("hsm", "ce", "sm"),
    "hsm-bimodal-dda10": smd_row("hsm", "bimodal", "dda10"),
}
# Tables 5-6 (+ the supplement's HSM rows): fine-tuned on KITTI 2015 from the UnrealStereo4K run.
for _parent in ("psm-original", "psm-ce-sm", "psm-bimodal-dda10",
                "hsm-original", "hsm-ce-sm", "hsm-bimodal-dda10"):
    PRESETS[f"{_parent}-kitti-ft"] = {
        **PRESETS[_parent], "data.dataset": "kitti2015", "data.flip": False,
        "data.test_split": "val", "sampling.method": "random", "optim.init_from": _parent,
    }
# fmt: on


def list_presets() -> list[str]:
    """Names of all presets (paper rows), in table order."""
    return list(PRESETS)
