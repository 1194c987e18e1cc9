"""Moved to :mod:`hsa_cli.inputs` (input files are not only recordings: the CSVs of `hsa
predict -i` and `hsa fit hsa-length` are opened the same way). Kept until the reader's
import moves."""

from hsa_cli.inputs import BoundedLines, open_input

__all__ = ["BoundedLines", "open_input"]
