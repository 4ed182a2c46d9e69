"""Damage to files ``torch.save`` wrote, for the loaders' tests."""

import zipfile


def flip_a_bit(path, member_suffix: str = "/data/0", at: int = 3) -> str:
    """Flip one bit of byte ``at`` of the stored (uncompressed) member whose name ends with
    ``member_suffix``, in place; returns the member's name."""
    with zipfile.ZipFile(path) as archive:
        info = next(i for i in archive.infolist() if i.filename.endswith(member_suffix))
    raw = bytearray(path.read_bytes())
    # local header: 30 bytes, then the name and the extra field (lengths at offsets 26 and 28)
    start = info.header_offset + 30 + int.from_bytes(raw[info.header_offset + 26: info.header_offset + 28], "little")
    start += int.from_bytes(raw[info.header_offset + 28: info.header_offset + 30], "little")
    raw[start + at] ^= 0x01
    path.write_bytes(raw)
    return info.filename
