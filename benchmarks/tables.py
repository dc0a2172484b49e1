"""Plain-text tables of the benchmark scripts."""

from __future__ import annotations

from typing import Sequence


def aligned(head: Sequence[str], body: Sequence[Sequence[object]]) -> str:
  """`head` and the rows of `body` in left-aligned columns two spaces apart, a rule under the
  head."""
  widths = [max(len(str(c)) for c in col) for col in zip(head, *body)]
  lines = ["  ".join(str(c).ljust(w) for c, w in zip(line, widths)) for line in (head, *body)]
  return "\n".join([lines[0], "-" * len(lines[0]), *lines[1:]])
