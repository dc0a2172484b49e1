"""Plain-text tables and JSON result files of the benchmark scripts."""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Sequence


def aligned(head: Sequence[str], body: Sequence[Sequence[object]]) -> str:
  """`head` and the rows of `body` in left-aligned columns two spaces apart, a rule under the
  head."""
  widths = [max(len(str(c)) for c in col) for col in zip(head, *body)]
  lines = ["  ".join(str(c).ljust(w) for c, w in zip(line, widths)) for line in (head, *body)]
  return "\n".join([lines[0], "-" * len(lines[0]), *lines[1:]])


def write_json(path: "str | os.PathLike", data: Any) -> pathlib.Path:
  """Writes `data` as indented JSON to `path` through a temporary file renamed over it, so a
  failed run leaves an earlier result untouched; returns the path."""
  out = pathlib.Path(path)
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.with_suffix(".tmp")
  tmp.write_text(json.dumps(data, indent=1, default=repr))
  os.replace(tmp, out)
  return out
