"""Strict notebook parameters: every notebook checks what papermill injected into it."""

from pathlib import Path

import nbformat
import pytest

from smdnets.paper.book.build import toc_notebooks
from smdnets.paper.book.notebook_params import (
    CHECK_TAG,
    check_cell_source,
    check_parameters,
    parameter_names,
)

REPO = Path(__file__).resolve().parents[1]


def test_check_parameters_accepts_declared_names_and_ipython_names():
    import math

    namespace = {"rho": 10, "profile": None, "In": [], "_": None, "math": math, "len": len}
    check_parameters(namespace, ["rho", "profile"])


def test_check_parameters_names_the_unknown_and_the_valid_ones():
    with pytest.raises(NameError) as err:
        check_parameters({"rho": 10, "gt_scale": 0}, ["rho", "gt_resolution"])
    message = str(err.value)
    assert "gt_scale" in message and "rho, gt_resolution" in message


def test_parameter_names_in_order():
    assert parameter_names("a = 1  # x\nb: int = 2\nc = None\n") == ["a", "b", "c"]


def _cells(name):
    nb = nbformat.read(REPO / "notebooks" / f"{name}.ipynb", as_version=4)
    return nb.cells


@pytest.mark.parametrize("name", toc_notebooks())
def test_every_notebook_checks_its_declared_parameters(name):
    """Right after the `parameters` cell comes the hidden check cell, declaring exactly the
    names the parameters cell assigns."""
    cells = _cells(name)
    index = next(i for i, c in enumerate(cells) if "parameters" in c.metadata.get("tags", []))
    check = cells[index + 1]
    tags = check.metadata.get("tags", [])
    assert CHECK_TAG in tags and "remove-cell" in tags, f"{name}: no check cell after parameters"
    assert check.source == check_cell_source(cells[index].source), f"{name}: stale declared list"


@pytest.mark.slow
def test_a_misspelt_parameter_fails_naming_the_valid_ones(tmp_path, monkeypatch):
    """`-p gt_scale 0` (the parameter is gt_resolution) fails before anything is trained."""
    import papermill

    monkeypatch.setenv("SMDNETS_PROFILE", "tiny")
    with pytest.raises(papermill.PapermillExecutionError) as err:
        papermill.execute_notebook(
            str(REPO / "notebooks" / "ablation.ipynb"),
            str(tmp_path / "out.ipynb"),
            parameters={"gt_scale": 0},
            kernel_name="python3",
            cwd=str(REPO),
            progress_bar=False,
        )
    assert "gt_scale" in str(err.value) and "gt_resolution" in str(err.value)


def test_the_injected_parameters_cell_is_hidden_in_the_book(tmp_path):
    from smdnets.paper.book.build import hide_injected_parameters

    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_code_cell("a = 1", metadata={"tags": ["parameters"]}),
        nbformat.v4.new_code_cell("a = 2", metadata={"tags": ["injected-parameters"]}),
    ]
    path = tmp_path / "nb.ipynb"
    nbformat.write(nb, path)
    hide_injected_parameters(path)
    tags = [c.metadata["tags"] for c in nbformat.read(path, as_version=4).cells]
    assert tags == [["parameters"], ["injected-parameters", "hide-input"]]
