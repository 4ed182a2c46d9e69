"""What ``torch.load(weights_only=True)`` reads back: checked before anything is written, so an
expensive result is never saved in a form its own loader refuses; and files read back checked
for corruption first."""

from __future__ import annotations

import collections
import io
import os
import zipfile
from pathlib import Path

import torch

# What the safe unpickler rebuilds as it was, by exact type: the builtins pickle writes as opcodes
# and the globals torch allows by default (collections.OrderedDict and Counter, set, complex,
# bytes, bytearray, tensors, dtypes, devices, sizes, layouts, qschemes). Exact types: a numpy
# float64 is a float subclass, but it pickles as a numpy object the safe loader refuses.
_LEAVES = (str, int, float, bool, type(None), complex, bytes, bytearray, torch.Tensor, torch.nn.Parameter, torch.dtype, torch.device,
           torch.Size, torch.layout, torch.qscheme)
_MAPPINGS = (dict, collections.OrderedDict, collections.Counter)
_COLLECTIONS = (list, tuple, set)
_FIX = "store str, int, float, bool, None, tensors, or lists, tuples and dicts of them (e.g. str(path), float(x), x.tolist())"


def _type_name(value) -> str:
    kind = type(value)
    return f"a {kind.__module__}.{kind.__qualname__}" if kind.__module__ != "builtins" else f"a {kind.__qualname__}"


def _first_unsafe(value, where: str) -> tuple[str, str] | None:
    """``(where, what)`` of the first entry the safe loader would refuse, or None."""
    kind = type(value)
    if kind in _LEAVES:
        return None
    if kind in _MAPPINGS:
        for key, item in value.items():
            found = _first_unsafe(key, f"{where} key {key!r}") or _first_unsafe(item, f"{where}[{key!r}]")
            if found:
                return found
        return None
    if kind not in _COLLECTIONS:
        return where, _type_name(value)
    for i, item in enumerate(value):
        found = _first_unsafe(item, f"{where} element {item!r}" if kind is set else f"{where}[{i}]")
        if found:
            return found
    return None


def check_loadable(value, name: str) -> None:
    """Raise ``TypeError`` naming the entry of ``value`` that ``torch.load(weights_only=True)``
    would refuse, before it is saved; ``name`` names ``value`` in the message (e.g. "metadata")."""
    found = _first_unsafe(value, name)
    if found is not None:
        where, what = found
        raise TypeError(f"{where} is {what}, which torch.load(weights_only=True) cannot read back: {_FIX}")
    # The walk is a screen; the safe loader itself has the last word (on the small, non-bulk part).
    buffer = io.BytesIO()
    torch.save(value, buffer)
    buffer.seek(0)
    try:
        torch.load(buffer, weights_only=True)
    except Exception as err:  # the safe unpickler's UnpicklingError, or what a broken __reduce__ raises
        raise TypeError(f"{name} cannot be read back by torch.load(weights_only=True) ({one_line(err)}): {_FIX}") from None


def one_line(err: BaseException) -> str:
    """The first sentence of an exception's message (loaders' messages run to paragraphs)."""
    lines = str(err).strip().splitlines()
    return lines[0].split(". ")[0].rstrip(".") if lines else type(err).__name__


def load_checked(path, what: str):
    """``torch.load(path, map_location="cpu", weights_only=True)`` of a file ``torch.save`` wrote, its
    archive's CRCs verified first (as :func:`check_archive` does); one-line ``ValueError``s naming
    ``path`` (``what``: the kind of file, e.g. "checkpoint") for a file that is corrupted, truncated
    or not a torch file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        bad = _bad_member(path)
        payload = None if bad else torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except Exception as err:  # truncated, empty or not a torch file: one line, not a traceback
        raise ValueError(f"{path} is not a readable {what} ({type(err).__name__}: {one_line(err)})") from None
    if bad:
        raise _corrupted(path, bad)
    return payload


def check_archive(path) -> None:
    """Raise ``ValueError`` naming ``path`` and the member where a member of the zip archive
    ``torch.save`` wrote fails its CRC-32. A file that is no readable archive passes: ``torch.load``
    names what is wrong with it."""
    # torch.load does not check the CRC-32 of the members it reads: a flipped bit in a weight would
    # load as another network. Reading the archive once more costs a small fraction of the load.
    try:
        bad = _bad_member(path)
    except (zipfile.BadZipFile, EOFError, ValueError, OSError):
        return
    if bad:
        raise _corrupted(path, bad)


def _bad_member(path) -> tuple[str, str] | None:
    """``(member, what is wrong)`` of the first member of the zip archive at ``path`` that cannot
    be read back intact, or ``None``; what fails to open as an archive raises.

    Only the central directory decides what is an archive: a member whose local header was
    damaged (its name length, compression method or flags) fails here as a corrupted member, not
    as "no archive", since ``torch.load``, which checks no CRC, reads it at the directory's offsets
    (a name length off by 8 loaded a ``log_z`` off by 3.6, with no error).
    """
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            try:
                with archive.open(info) as member:
                    while member.read(1 << 20):
                        pass
            except zipfile.BadZipFile as err:
                return info.filename, "fails its CRC-32 check" if "CRC" in str(err) else f"has a damaged header ({one_line(err)})"
            except Exception as err:  # an unknown compression or an encryption flag from a damaged header, truncated data
                return info.filename, f"cannot be read ({type(err).__name__}: {one_line(err)})"
    return None


def _corrupted(path, bad: tuple[str, str]) -> ValueError:
    member, what = bad
    return ValueError(f"{path} is corrupted: its member {member} {what} (restore it or delete it to start afresh)")
