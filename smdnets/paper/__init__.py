"""The paper companion: the tables' rows and claims, reproduction, reports, figures, the status
page and the book build.

Imports the engine and the core. Nothing in the package imports it but the CLI; notebooks and
tests do.
"""

__all__ = []
