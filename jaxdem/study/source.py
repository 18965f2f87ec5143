"""Where a value came from: errors that name the file, the line and the field.

Contract: every bad input in a study or model file raises :class:`StudyError`,
whose message reads ``FILE:LINE: FIELD: what is wrong`` (``LINE`` is 1-based;
0 when no line applies, e.g. a missing file). :class:`TomlLines` finds the line
of a key in a TOML file, which ``tomllib`` does not report: tables are named by
paths such as ``("experiment", 2, "material")`` (the third ``[[experiment]]``'s
material table); a key that is not found falls back to its table's header line,
then to line 1, so an error always points somewhere sensible.
"""

from __future__ import annotations

import re
from pathlib import Path


class StudyError(ValueError):
    """Bad input in a study, measurement or model file."""

    def __init__(self, file, line: int, field: str, message: str):
        self.file, self.line, self.field, self.reason = str(file), int(line or 0), field, message
        where = f"{self.file}:{self.line}" if self.line else self.file
        super().__init__(f"{where}: {field}: {message}" if field else f"{where}: {message}")


_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"""^\s*((?:[A-Za-z0-9_\-]+|"[^"]*"|'[^']*')(?:\s*\.\s*(?:[A-Za-z0-9_\-]+|"[^"]*"|'[^']*'))*)\s*=""")


def _parts(dotted: str) -> list[str]:
    return [p.strip().strip("\"'") for p in re.split(r"\.(?=(?:[^\"']*[\"'][^\"']*[\"'])*[^\"']*$)", dotted)]


class TomlLines:
    """Line numbers of tables and keys in one TOML text (simple, hand-written files: one key per line)."""

    def __init__(self, path, text: str):
        self.path = Path(path)
        self._lines: dict[tuple, int] = {}
        counters: dict[tuple, int] = {}  # array-of-tables name -> index of its last element
        table: tuple = ()
        in_multiline = False
        for number, raw in enumerate(text.splitlines(), 1):
            if in_multiline:  # inside a multi-line string: no keys here
                in_multiline = raw.count('"""') % 2 == 0 and raw.count("'''") % 2 == 0
                continue
            header = _HEADER.match(raw)
            if header:
                table = self._table(_parts(header.group(2)), header.group(1) == "[[", counters)
                self._lines.setdefault(table, number)
                continue
            key = _KEY.match(raw)
            if key:
                parts = _parts(key.group(1))
                path = table + tuple(parts)
                self._lines.setdefault(path, number)
                for k in range(1, len(parts)):  # dotted keys also define their tables
                    self._lines.setdefault(table + tuple(parts[:k]), number)
                if raw.count('"""') % 2 == 1 or raw.count("'''") % 2 == 1:
                    in_multiline = True

    @staticmethod
    def _table(parts, is_array: bool, counters: dict) -> tuple:
        path: tuple = ()
        for k, name in enumerate(parts):
            plain = tuple(p for p in path if not isinstance(p, int)) + (name,)
            last = k == len(parts) - 1
            if last and is_array:
                counters[plain] = counters.get(plain, -1) + 1
                # a new element forgets the sub-tables of the previous one
                for other in [c for c in counters if len(c) > len(plain) and c[: len(plain)] == plain]:
                    del counters[other]
            path = path + (name,)
            if plain in counters:
                path = path + (counters[plain],)
        return path

    def line(self, *path) -> int:
        """Line of the key or table at ``path``; falls back to the nearest enclosing table, then 1."""
        path = tuple(path)
        while path:
            if path in self._lines:
                return self._lines[path]
            path = path[:-1]
        return 1

    def error(self, path: tuple, field: str, message: str) -> StudyError:
        return StudyError(self.path, self.line(*path), field, message)


def read_toml(path) -> tuple[dict, TomlLines]:
    """Parse a TOML file; a missing file or a syntax error is a :class:`StudyError`."""
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise StudyError(path, 0, "", "file does not exist")
    text = path.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        # tomllib's message ends with "(at line L, column C)"
        m = re.search(r"at line (\d+)", str(e))
        raise StudyError(path, int(m.group(1)) if m else 0, "", f"not valid TOML: {e}") from None
    return data, TomlLines(path, text)
