"""Undo the shell's brace expansion of Hydra overrides, so dict overrides work unquoted.

Unquoted, bash brace-expands ``tasks.new={1:[2,2],2:[2,3]}`` into the words
``tasks.new=1:[2 tasks.new=2] tasks.new=2:[2 tasks.new=3]`` before Python sees them (two brace
groups in one word give their cartesian product). :func:`rejoin_overrides` finds runs of
consecutive words for one key that are not valid overrides on their own and replaces each run by
the single word whose brace expansion gives exactly that run and which is a valid override.
Quoting the override (``'tasks.new={1:[2,2]}'``) skips all of this; zsh users must quote.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from itertools import pairwise


def brace_expand(word: str) -> list[str]:
    """Bash's comma brace expansion of one word, in bash's order (``a{b,c}{d,e}`` -> ``abd abe
    acd ace``: the leftmost group varies slowest). ``${...}`` and groups without a top-level
    comma stay literal."""
    start = 0
    while True:
        opening = word.find("{", start)
        if opening < 0:
            return [word]
        closing, commas = _matching_brace(word, opening)
        if closing is None:
            return [word]
        if commas and (opening == 0 or word[opening - 1] != "$"):
            bounds = [opening, *commas, closing]
            alternatives = [word[a + 1 : b] for a, b in pairwise(bounds)]
            head, tail = word[:opening], word[closing + 1 :]
            return [head + rest for alternative in alternatives for rest in brace_expand(alternative + tail)]
        start = opening + 1


def _matching_brace(word: str, opening: int) -> tuple[int | None, list[int]]:
    depth, commas = 0, []
    for i in range(opening, len(word)):
        if word[i] == "{":
            depth += 1
        elif word[i] == "}":
            depth -= 1
            if depth == 0:
                return i, commas
        elif word[i] == "," and depth == 1:
            commas.append(i)
    return None, []


def unexpand(words: Sequence[str], accept: Callable[[str], bool]) -> str | None:
    """The word whose brace expansion is ``words`` and that ``accept`` takes, or None."""
    words = list(words)
    for candidate in _templates(words):
        if brace_expand(candidate) == words and accept(candidate):
            return candidate
    return None


def _templates(words: list[str]) -> Iterator[str]:
    """Candidate words, from the innermost (fastest varying) brace group outwards."""
    if len(words) == 1:
        yield words[0]
        return
    n = len(words)
    for size in (d for d in range(2, n + 1) if n % d == 0):
        rows = [words[i : i + size] for i in range(0, n, size)]
        for collapsed in _collapse_rows(rows):
            yield from _templates(collapsed)


def _collapse_rows(rows: list[list[str]]) -> Iterator[list[str]]:
    """Every way of writing each row as ``head + {parts} + tail`` with the same parts and tail."""
    first = rows[0]
    shortest = min(len(w) for w in first)
    prefix = _common_length(first, shortest)
    suffix = _common_length([w[::-1] for w in first], shortest)
    for p in range(prefix, -1, -1):
        for s in range(min(suffix, shortest - p), -1, -1):
            parts = [w[p : len(w) - s] for w in first]
            tail = first[0][len(first[0]) - s :]
            collapsed = []
            for row in rows:
                head = row[0][: max(0, len(row[0]) - s - len(parts[0]))]
                if any(w != head + part + tail for w, part in zip(row, parts, strict=True)):
                    break
                collapsed.append(head + "{" + ",".join(parts) + "}" + tail)
            else:
                yield collapsed


def _common_length(words: list[str], limit: int) -> int:
    n = 0
    while n < limit and all(w[n] == words[0][n] for w in words):
        n += 1
    return n


def rejoin_overrides(args: Sequence[str], is_valid: Callable[[str], bool]) -> list[str]:
    """``args`` with every brace-expanded override put back together (see the module doc).

    A run is consecutive ``key=value`` words with one key, at least one of them invalid on its
    own; a run that no valid word expands to is left as it is (the parser then reports it).
    """
    out: list[str] = []
    i = 0
    while i < len(args):
        key = _key(args[i])
        j = i + 1
        while key is not None and j < len(args) and _key(args[j]) == key:
            j += 1
        run = list(args[i:j])
        joined = unexpand(run, is_valid) if len(run) > 1 and not all(map(is_valid, run)) else None
        out.extend([joined] if joined else run)
        i = j
    return out


def _key(arg: str) -> str | None:
    return arg.split("=", 1)[0] if "=" in arg and not arg.startswith("-") else None
