"""train/common: brace-expanded overrides and keys no run reads refused, one-line errors, atomic writes, flattening."""

from __future__ import annotations

import re
import subprocess

import pytest
from common.config import ConfigError, config_errors, one_line
from common.overrides import check_brace_expanded, check_known_keys
from common.results import flatten, write_atomic
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException

from .conftest import CONFIGS, load_entry_point, main_in_process

OVERRIDES = [
    "tasks.new={1:[2,2],2:[2,3],3:[4,5]}",
    "tasks.components=[{1:[2,2],2:[2,2],3:[4,5]},{1:[3,3],2:[3,3],3:[5,4]}]",
    "tasks.new={1:[1,1],2:[1,1],3:[1,1]}",  # the alternatives share characters with their neighbours
    "tasks.new={1:[2,2],2:[2,3],3:[4,5]},{1:[3,3],2:[3,3],3:[5,5]}",  # a sweep of two dicts
]


def bash_words(word: str) -> list[str]:
    """The words bash makes of ``word`` unquoted."""
    done = subprocess.run(
        ["bash", "-c", f'for w in {word}; do printf "%s\\n" "$w"; done'], capture_output=True, text=True, check=True
    )
    return done.stdout.splitlines()


@pytest.mark.parametrize("override", OVERRIDES)
def test_a_dict_override_the_shell_brace_expanded_is_refused_with_the_fix(override):
    words = bash_words(override)
    assert len(words) > 1
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: .* the shell brace-expanded into several words: quote it, e.g. '"):
        check_brace_expanded(["-m", *words, "seed=1"])
    check_brace_expanded(["-m", override, "seed=1"])  # quoted: one word, accepted


def test_valid_overrides_are_left_alone():
    check_brace_expanded(["kernel.precision=[1,1],[1,4]", "x=a:1", "hydra.run.dir=out", "--cfg", "job"])


def test_one_line_joins_causes_and_drops_bookkeeping():
    try:
        try:
            raise ValueError("Key 'kapa' not in 'TasksConfig'\n    full_key: tasks.kapa\n    object_type=dict")
        except ValueError as cause:
            raise HydraException("Could not override 'tasks.kapa'.\nTo append use +tasks.kapa=3") from cause
    except HydraException as err:
        assert one_line(err) == "Could not override 'tasks.kapa'. To append use +tasks.kapa=3: Key 'kapa' not in 'TasksConfig'"
    with pytest.raises(ConfigError, match="^world: bad$"), config_errors("world"):
        raise ValueError("bad")


def test_write_atomic_keeps_the_old_file_when_writing_fails(tmp_path, monkeypatch):
    path = write_atomic(tmp_path / "results.json", "old")
    monkeypatch.setattr("os.replace", lambda *args: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):
        write_atomic(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_flatten_keeps_numeric_leaves():
    tree = {"a": {"b": [1, 2.5], "c": "text", "d": True}, "config": {"x": 1}}
    assert flatten(tree, skip=("config",)) == {"a.b.0": 1.0, "a.b.1": 2.5}


def test_a_dict_without_lists_brace_expanded_is_refused_as_a_key_given_twice():
    words = bash_words("cost.weights={a:1,b:2}")
    assert words == ["cost.weights=a:1", "cost.weights=b:2"]
    with pytest.raises(ConfigError, match=r"^cost.weights is given more than once; .* quote it"):
        check_brace_expanded(words)


def test_a_plain_key_given_twice_is_not_called_brace_expanded():
    with pytest.raises(ConfigError, match=r"^learned.starts.reference_episodes is given more than once \(learned.starts.reference_episodes=1 and learned.starts.reference_episodes=4\): give it once$"):
        check_brace_expanded(["learned.starts.reference_episodes=1", "learned.starts.reference_episodes=4"])


@pytest.mark.parametrize(
    ("entry", "args", "message"),
    [
        ("discrete", ["+episdoes=3"], r"episdoes: no such key \(did you mean episodes\?\)"),
        ("discrete", ["+tasks.kapa=3"], r"tasks.kapa: no such key \(did you mean tasks.kappa\?\)"),
        ("discrete", ["-m", "+episdoes=3"], r"episdoes: no such key \(did you mean episodes\?\)"),  # a sweep: before any job
        ("continuous", ["+seedz=5"], r"seedz: no such key \(did you mean seed\?\)"),
        ("continuous", ["+cost.foo=1"], r"cost.foo: no such key \(cost has goal, pair, pairs\)"),
        ("desirability", ["+learned.foo=1"], r"learned.foo: no such key \(learned has conditioned, network, region, starts, team, "),
    ],
)
def test_a_key_added_with_plus_that_no_run_reads_is_refused_before_anything_is_written(entry, args, message, tmp_path, capsys):
    folder = tmp_path / "run"
    assert main_in_process(entry, *args, f"hydra.run.dir={folder}", f"hydra.sweep.dir={folder}") == 2
    assert re.fullmatch(rf"error: {message}[^\n]*\n", stderr := capsys.readouterr().err), stderr
    assert not folder.exists()


def test_a_key_added_to_a_dict_of_the_users_own_keys_is_read(tmp_path):
    """``kernels`` is the user's {name: kernel}: +kernels.NAME=... adds a kernel, which the run uses."""
    continuous = load_entry_point("continuous")
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("continuous", overrides=["quick=true", "+kernels.sharp={_target_:torch_lsoc.kernel_log_weights,_partial_:true,precision:0.01}"])
    check_known_keys(cfg)
    assert sorted(continuous.build(continuous.shrink(cfg)).log_weights) == ["balanced", "identity", "sharp"]
