"""What the safe loader reads back: plain data passes, anything else is refused before it is saved, naming where."""

import pathlib

import pytest
import torch

from torch_lsoc._safe_load import check_loadable


def test_plain_metadata_passes():
    check_loadable({"targets": [[1, 2], [3, 4]], "kappa": 100.0, "name": "paper", "ok": True, "none": None,
                    "tensor": torch.zeros(2)}, "metadata")


@pytest.mark.parametrize("bad", [pathlib.Path("x"), {1, 2}, object()])
def test_anything_the_safe_loader_cannot_rebuild_is_refused_naming_its_place(bad):
    with pytest.raises(TypeError, match=r"metadata\['run'\]\[0\] is .*torch.load\(weights_only=True\) cannot read back"):
        check_loadable({"run": [bad]}, "metadata")
