"""Strict notebook parameters: a misspelt papermill ``-p`` fails at once instead of running the
default.

Papermill injects the parameters it is given in a cell after the one tagged ``parameters`` and
only warns ("Passed unknown parameter") about a name that cell does not declare; the notebook
then runs its defaults. Every notebook of ``notebooks/`` therefore calls :func:`check_parameters`
in a hidden cell right after its ``parameters`` cell (and after papermill's injected cell), with
the names that ``parameters`` cell assigns; ``tests/test_notebook_params.py`` checks that the
declared names are exactly those.
"""

from __future__ import annotations

import ast
import difflib
import types

__all__ = ["CHECK_TAG", "check_cell_source", "check_parameters", "parameter_names"]

#: Tags of the cell that calls :func:`check_parameters` (hidden from the book).
CHECK_TAG = "check-parameters"


def _is_parameter_value(value) -> bool:
    """Whether ``value`` can be a papermill parameter (a literal, not a module or a function)."""
    return not isinstance(
        value, types.ModuleType | types.FunctionType | types.BuiltinFunctionType | type
    )


def check_parameters(namespace: dict, declared) -> None:
    """Raise ``NameError`` when ``namespace`` holds a parameter the notebook does not declare.

    Args:
        namespace: the notebook's ``globals()``, right after its parameters (and papermill's
            injected parameters) cell.
        declared: the names the ``parameters`` cell assigns.

    Names that IPython itself puts in the namespace (``In``, ``Out``, ``get_ipython``, ...),
    names starting with ``_``, modules, functions and classes are not parameters.
    """
    declared = list(declared)
    hidden: set[str] = set()
    shell = namespace.get("get_ipython")
    if callable(shell):
        try:
            hidden = set(shell().user_ns_hidden)
        except Exception:  # not inside IPython: only the other rules apply
            hidden = set()
    unknown = sorted(
        name
        for name, value in namespace.items()
        if not name.startswith("_")
        and name not in hidden
        and name not in declared
        and name not in ("In", "Out", "exit", "quit", "get_ipython")
        and _is_parameter_value(value)
    )
    if not unknown:
        return
    hints = []
    for name in unknown:
        close = difflib.get_close_matches(name, declared, n=1, cutoff=0.4)
        if close:
            hints.append(f"{name} -> {close[0]}?")
    hint = f" (did you mean: {', '.join(hints)})" if hints else ""
    raise NameError(
        f"unknown notebook parameter(s): {', '.join(unknown)}{hint}. "
        f"The parameters of this notebook are: {', '.join(declared)}."
    )


def parameter_names(source: str) -> list[str]:
    """The names a ``parameters`` cell assigns, in order."""
    names = []
    for node in ast.parse(source).body:
        if isinstance(node, ast.Assign):
            names += [t.id for t in node.targets if isinstance(t, ast.Name)]
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.append(node.target.id)
    return names


def check_cell_source(parameters_source: str) -> str:
    """The source of the check cell for a notebook whose ``parameters`` cell is given."""
    names = ", ".join(f'"{n}"' for n in parameter_names(parameters_source))
    return (
        "from smdnets.paper.book.notebook_params import check_parameters as _check\n\n"
        f"_check(globals(), [{names}])"
    )
