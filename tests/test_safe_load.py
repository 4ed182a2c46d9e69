"""What the safe loader reads back: plain data passes, anything else is refused before it is saved, naming where;
a file read back is checked for corruption first."""

import collections
import io
import pathlib
import zipfile

import pytest
import torch

from torch_lsoc._safe_load import check_archive, check_loadable, load_checked


def weights_only_round_trip(value):
    buffer = io.BytesIO()
    torch.save(value, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def test_plain_metadata_passes():
    check_loadable({"targets": [[1, 2], [3, 4]], "kappa": 100.0, "name": "paper", "ok": True, "none": None,
                    "tensor": torch.zeros(2)}, "metadata")


# What torch.load(weights_only=True) reads back as it was (checked against the installed torch below).
READABLE = [collections.OrderedDict(a=1), torch.nn.Linear(2, 2).state_dict(), {1, (2, "b")}, collections.Counter("aab"), 1 + 2j,
            b"\x00\xff", bytearray(b"x"), {(1, "a"): 1, b"k": 2, 1j: 3, None: 4}, torch.strided, torch.per_tensor_affine,
            torch.Size([2, 3]), torch.nn.Parameter(torch.ones(1)), {torch.float32: torch.device("cpu")}]  # fmt: skip
UNREADABLE = [pathlib.Path("x"), frozenset({1}), object(), range(2), slice(1), ..., collections.deque([1]),
              collections.defaultdict(int)]  # fmt: skip


@pytest.mark.parametrize("value", READABLE, ids=lambda v: type(v).__name__)
def test_whatever_the_safe_loader_reads_back_passes(value):
    back = weights_only_round_trip(value)
    assert type(back) is type(value)
    check_loadable({"run": [value]}, "metadata")


@pytest.mark.parametrize("bad", UNREADABLE, ids=lambda v: type(v).__name__)
def test_anything_the_safe_loader_cannot_rebuild_is_refused_naming_its_place(bad):
    with pytest.raises(Exception, match="Weights only load failed"):
        weights_only_round_trip(bad)
    with pytest.raises(TypeError, match=r"metadata\['run'\]\[0\] is .*torch.load\(weights_only=True\) cannot read back"):
        check_loadable({"run": [bad]}, "metadata")


def test_an_unreadable_key_or_set_element_is_named():
    with pytest.raises(TypeError, match=r"metadata key \(PosixPath\('x'\),\)\[0\] is a pathlib.*PosixPath"):
        check_loadable({(pathlib.Path("x"),): 1}, "metadata")
    with pytest.raises(TypeError, match=r"metadata element frozenset\(\) is a frozenset"):
        check_loadable({frozenset()}, "metadata")


def test_a_corrupted_or_foreign_file_is_refused_naming_it(tmp_path):
    path = tmp_path / "state.pt"
    torch.save({"x": torch.arange(64.0)}, path)
    assert torch.equal(load_checked(path, "state")["x"], torch.arange(64.0))
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info = next(i for i in archive.infolist() if i.filename.endswith("/data/0"))
    raw[raw.index(torch.arange(64.0).numpy().tobytes(), info.header_offset) + 100] ^= 0x01
    path.write_bytes(raw)
    with pytest.raises(ValueError, match=r"state.pt is corrupted: its member .*/data/0 fails its CRC-32 check"):
        load_checked(path, "state")
    (tmp_path / "text.pt").write_text("not a torch file")
    with pytest.raises(ValueError, match=r"text.pt is not a readable state \(BadZipFile"):
        load_checked(tmp_path / "text.pt", "state")
    with pytest.raises(FileNotFoundError, match="no state at"):
        load_checked(tmp_path / "missing.pt", "state")


@pytest.mark.parametrize("header, field, change", [("local", 26, 8), ("central", 10, 99), ("central", 8, 1)],
                         ids=["local_name_length", "central_compression", "central_encrypted_flag"])
def test_a_member_with_a_damaged_header_is_refused_not_loaded(tmp_path, header, field, change):
    # Local file header: name length at byte 26; central directory entry (46 bytes, then the name):
    # flags at 8, method at 10. torch.load reads members at the directory's offsets and checks no
    # CRC: a local name length off by 8 loaded other bytes.
    path = tmp_path / "state.pt"
    torch.save({"x": torch.arange(64.0)}, path)
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info = next(i for i in archive.infolist() if i.filename.endswith("/data/0"))
    start = info.header_offset if header == "local" else raw.rindex(info.filename.encode()) - 46
    at = start + field
    raw[at : at + 2] = (int.from_bytes(raw[at : at + 2], "little") + change).to_bytes(2, "little")
    path.write_bytes(raw)
    with pytest.raises(ValueError, match=r"state.pt is corrupted: its member .*/data/0 (has a damaged header|cannot be read)"):
        load_checked(path, "state")
    with pytest.raises(ValueError, match=r"state.pt is corrupted: its member .*/data/0"):
        check_archive(path)
