"""The noise object: named streams with the seeds the paper's runs were made with, reproducible."""

import pytest
import torch

from torch_lsoc.studies import COMPOSITE, NoiseStreams


def test_each_purpose_has_its_documented_seed():
    s = NoiseStreams(3)
    assert s.seed_of("plant") == 3 and s.seed_of("open_loop") == 3
    assert s.seed_of("controller", 1) == 3001 and s.seed_of("controller", COMPOSITE) == 3999
    assert s.seed_of("fresh_episode", 4) == 3 * 100_003 + 4 + 1
    assert s.seed_of("reference_controller", 2) == 10_002 and s.seed_of("reference_plant", 2) == 11_002
    assert s.seed_of("team_round", 10 * 2 + 1) == 60_000 + 3000 + 21


def test_the_same_seed_draws_the_same_numbers_and_another_seed_others():
    a, b = NoiseStreams(5).generator("plant"), NoiseStreams(5).generator("plant")
    assert torch.equal(torch.randn(8, generator=a), torch.randn(8, generator=b))
    assert not torch.equal(torch.randn(8, generator=NoiseStreams(5).generator("controller", 1)),
                           torch.randn(8, generator=NoiseStreams(6).generator("controller", 1)))


def test_fresh_plant_noise_is_each_episodes_own_stream():
    s = NoiseStreams(2)
    noise = s.fresh_plant_noise(7, 3, 4, 2, torch.float64)
    assert noise.shape == (7, 3, 4, 2) and noise.dtype == torch.float64
    for e in range(3):
        alone = torch.randn((7, 4, 2), generator=torch.Generator().manual_seed(s.seed_of("fresh_episode", e)), dtype=torch.float64)
        assert torch.equal(noise[:, e], alone)


def test_an_unknown_purpose_is_refused_naming_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown noise purpose 'plnat': one of \['controller', "):
        NoiseStreams(0).generator("plnat")


def seed_meetings(run_seed: int) -> set[tuple[tuple[str, int], tuple[str, int]]]:
    """Pairs of (purpose, index) of different purposes on one seed, over the indices the studies use."""
    s = NoiseStreams(run_seed)
    indices = {"plant": [0], "open_loop": [0], "region": [0], "controller": [*range(10), COMPOSITE], "fresh_episode": range(1000),
               "reference_controller": range(10), "reference_plant": range(10), "team_round": range(100)}
    by_seed: dict[int, list[tuple[str, int]]] = {}
    for purpose, their in indices.items():
        for i in their:
            by_seed.setdefault(s.seed_of(purpose, i), []).append((purpose, i))
    return {(a, b) for users in by_seed.values() for a in users for b in users if a < b and a[0] != b[0]}


def test_the_streams_meet_only_where_the_module_says():
    """The seeds are kept so the paper's numbers reproduce: a new meeting, or one gone, is a change of seeds."""
    plant_like = {(("controller", 0), ("open_loop", 0)), (("controller", 0), ("plant", 0)), (("controller", 0), ("region", 0)),
                  (("open_loop", 0), ("plant", 0)), (("open_loop", 0), ("region", 0)), (("plant", 0), ("region", 0))}
    fresh = {(("controller", e + 1), ("fresh_episode", e)) for e in range(9)} | {(("controller", COMPOSITE), ("fresh_episode", COMPOSITE - 1))}
    assert seed_meetings(0) == plant_like | fresh
    assert seed_meetings(1) == seed_meetings(7) == {(("open_loop", 0), ("plant", 0))}
