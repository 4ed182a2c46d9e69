"""Checkpoints of learned values: atomic, loadable with ``weights_only=True``, and checked on load.

A checkpoint carries the network's ``state_dict`` (weights and the input/value normalisation), its
architecture, the training state (optimiser, schedule, step, random stream, loss history) and a
fingerprint of the problem it was trained for: ``λ``, ``σ``, ``t_f``, the task count, and the
dynamics, running cost and final costs evaluated at fixed probe states drawn from the network's
own normalisation. Loading against a configured problem re-evaluates the fingerprint and names
the first part that differs, so a network is never used for a problem it was not trained on.
The archive's CRCs are verified before anything is unpickled, so a corrupted weight is refused.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import torch
from torch import Tensor

from ..._atomic import write_atomic
from ..._safe_load import load_checked
from ..._validate import check_compatible, tolerance
from ._value import ConditionedValueNetwork, ValueNetwork

FORMAT = "torch_lsoc.learned_value/1"
N_PROBES = 8
# Probe values are recomputed on load by the configured problem, possibly in another dtype.
# Architecture settings added after the first checkpoints: those were built as these (every
# coordinate actuated in one MLP, the additive form, no quadratic form).
_ARCHITECTURE_BEFORE = {"actuated": None, "actuated_scale": 1.0, "final_blend": None, "quadratic_degree": None}


def probe_inputs(network) -> tuple[Tensor, Tensor, Tensor | None]:
    """Fixed probe states ``(N_PROBES, nx)``, times and parameters from the network's normalisation."""
    g = torch.Generator().manual_seed(20240101)
    z = torch.randn((N_PROBES, network.nx), generator=g, dtype=torch.float64).to(network.dtype).to(network.device)
    x = network.x_mean + network.x_scale * z
    t = torch.linspace(0.0, network.t_final, N_PROBES, dtype=network.dtype, device=network.device)
    params = None
    if network.n_params:
        zp = torch.randn((N_PROBES, network.n_params), generator=g, dtype=torch.float64).to(network.dtype).to(network.device)
        params = network.p_mean + network.p_scale * zp
    return x, t, params


def problem_fingerprint(network, dynamics, noise, running_cost) -> dict:
    """What the network was trained for, as numbers and tensors (see the module doc)."""
    x, t, params = probe_inputs(network)
    out = {
        "nx": network.nx, "nu": dynamics.nu, "n_tasks": network.n_tasks, "n_params": network.n_params,
        # λ of the problem's noise, not of the network: a loaded network takes the saved λ, so only
        # the configured one can differ from it.
        "lam": float(noise.lam), "t_final": float(network.t_final), "sigma": noise.sigma.detach().cpu(),
        "drift": torch.stack([dynamics.drift(x[i], float(t[i])) for i in range(N_PROBES)]).cpu(),
        "control_matrix": dynamics.control_matrix(x).cpu(),
        "final_cost": network.final_value(x, params).detach().cpu(),
    }
    if running_cost is not None:
        out["running_cost"] = torch.stack([running_cost(x[i], float(t[i])) for i in range(N_PROBES)]).detach().cpu()
    return out


def fingerprint_mismatch(saved: dict, current: dict, dtype: torch.dtype) -> str | None:
    """The first part of ``current`` that differs from ``saved``, described, or ``None``."""
    names = {"sigma": "model noise σ", "lam": "λ", "t_final": "final time t_f", "drift": "dynamics (drift)",
             "control_matrix": "dynamics (control matrix B)", "running_cost": "running cost", "final_cost": "final costs (tasks)",
             "n_tasks": "number of tasks", "nx": "state dimension", "nu": "control dimension", "n_params": "task parameters"}
    for key in names:
        if (key in saved) != (key in current):
            return f"{names[key]}: {'present' if key in saved else 'absent'} when trained, {'present' if key in current else 'absent'} now"
        if key not in saved:
            continue
        a, b = saved[key], current[key]
        if isinstance(a, Tensor):
            tol = tolerance("checkpoint_probe", dtype)
            same = a.shape == b.shape and torch.allclose(a.double(), b.double(), rtol=tol, atol=tol)
        else:
            same = a == b
        if not same:
            return f"{names[key]}: trained with {_shown(a)}, configured {_shown(b)}{_largest_difference(a, b)}"
    return None


def _largest_difference(a, b) -> str:
    """Where two tensors of one shape differ most, and both values there (their first entries may agree)."""
    if not isinstance(a, Tensor) or a.shape != b.shape or a.numel() == 0:
        return ""
    gap = (a.double() - b.double()).abs().nan_to_num(nan=torch.inf)
    index = tuple(int(i) for i in torch.unravel_index(gap.argmax(), gap.shape))
    return f" (most at index {index}: {a[index].item()!r} when trained, {b[index].item()!r} now)"


def _shown(value) -> str:
    if not isinstance(value, Tensor):
        return repr(value)
    flat = value.flatten()
    return f"{flat[:4].tolist()}{'…' if flat.numel() > 4 else ''}"


def save_checkpoint(path, network, *, dynamics, noise, running_cost, training: dict | None = None) -> Path:
    """Write ``network`` (and the optional ``training`` state) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, **network_record(network, dynamics, noise, running_cost), "training": training}
    write_atomic(path, lambda f: torch.save(payload, f))
    return path


def network_record(network, dynamics, noise, running_cost) -> dict:
    """What a checkpoint holds of ``network``: its kind, architecture (with dtype), ``state_dict`` and problem fingerprint."""
    return {
        "kind": type(network).__name__,
        "architecture": {**network.architecture, "dtype": str(network.dtype).removeprefix("torch.")},
        "state_dict": {k: v.detach().cpu() for k, v in network.state_dict().items()},
        "fingerprint": problem_fingerprint(network, dynamics, noise, running_cost),
    }


def read_checkpoint(path) -> dict:
    """The raw payload (CRCs verified, safe ``weights_only`` unpickling), with a clear error for other files."""
    payload = load_checked(path, "checkpoint")
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not a torch_lsoc learned-value checkpoint")
    return payload


def saved_architecture(payload: dict) -> dict:
    """The checkpoint's architecture (the network's keyword arguments and ``dtype``), the settings it predates as they were then."""
    return {**_ARCHITECTURE_BEFORE, **payload["architecture"]}


def changed_keys(saved: dict, ours: dict) -> list[str]:
    """The keys whose values differ between two settings dicts (one missing counts), sorted."""
    return sorted(k for k in saved.keys() | ours.keys() if saved.get(k) != ours.get(k))


def check_same_config(path, saved: dict, ours: dict) -> None:
    """Refuse to resume ``path``, trained with ``saved``, under another configuration ``ours``, naming what differs."""
    if saved != ours:
        raise ValueError(f"{path} was trained with another configuration ({', '.join(changed_keys(saved, ours))} differ): "
                         "resume with the same one or start a new checkpoint")


def architecture_mismatch(payload: dict, network) -> str | None:
    """What of ``network``'s kind, architecture and dtype differs from the checkpoint's, described, or ``None``."""
    if payload["kind"] != type(network).__name__:
        return f"kind: {payload['kind']} when trained, {type(network).__name__} now"
    saved = saved_architecture(payload)
    if saved["actuated"] is None:
        saved["actuated"] = [True] * network.nx
    ours = {**network.architecture, "dtype": str(network.dtype).removeprefix("torch.")}
    changed = changed_keys(saved, ours)
    if not changed:
        return None
    return ", ".join(f"{k}: {saved.get(k)!r} when trained, {ours.get(k)!r} now" for k in changed)


def resume_mismatch(record: dict, network, dynamics, noise, running_cost) -> str | None:
    """Why ``network`` may not take the saved :func:`network_record` ``record`` (its kind, architecture,
    dtype or problem differ), described after the file's name, or ``None``; ``network`` is left as it was."""
    differs = architecture_mismatch(record, network)
    if differs is not None:
        return f"holds another network ({differs}): resume with the same one or start a new checkpoint"
    fp = record["fingerprint"]
    for key in ("nx", "n_tasks", "n_params"):  # what the weights' shapes follow: checked before they are loaded
        if fp[key] != getattr(network, key):
            return f"was trained for another problem: its {key} is {fp[key]}, the network's {getattr(network, key)}"
    # The fingerprint's probes come from the saved normalisation: taken on a copy, so the network is not touched.
    candidate = copy.deepcopy(network)
    candidate.load_state_dict(record["state_dict"])
    differs = fingerprint_mismatch(fp, problem_fingerprint(candidate, dynamics, noise, running_cost), network.dtype)
    return None if differs is None else f"was trained for another problem: its {differs}"


def load_value_network(path, final_cost, *, dynamics, noise, running_cost, device=None, dtype=None, t_final=None):
    """The network saved at ``path``, checked against the configured problem.

    Args:
        final_cost: the configured ``F``-task final cost (or conditioned family) the network was
            trained on; dynamics, noise, running_cost: the configured problem, in the network's dtype.
        t_final: the configured final time, or ``None`` to take the checkpoint's (the network's
            ``t_final`` then says which it is).
        dtype: the dtype to build the network in (``None``: the one it was saved in); another one
            casts the saved weights (float64 to float32 rounds them) and checks the fingerprint to
            the float32 tolerance (the saved probes or the new ones hold float32 rounding).
    Raises:
        ValueError: when the checkpoint belongs to another problem (naming what differs).
        TypeError: when the configured problem is in another dtype or on another device than the network.
    """
    payload = read_checkpoint(path)
    arch = saved_architecture(payload)
    saved_dtype = getattr(torch, arch.pop("dtype"))
    dtype = saved_dtype if dtype is None else dtype
    fp = payload["fingerprint"]
    kind = {"ValueNetwork": ValueNetwork, "ConditionedValueNetwork": ConditionedValueNetwork}[payload["kind"]]
    n_tasks = 1 if kind is ConditionedValueNetwork else getattr(final_cost, "n_tasks", None)
    shape = {"nx": getattr(final_cost, "nx", None), "n_tasks": n_tasks, "n_params": getattr(final_cost, "n_params", 0)}
    for key, value in shape.items():
        if value != fp[key]:
            raise ValueError(f"{path} was trained for another problem: its {key} is {fp[key]}, the configured final cost has {value}")
    # A value of another final time solves another problem: its closed loop would leave the network's time range part way.
    if t_final is not None and not math.isclose(float(t_final), fp["t_final"], rel_tol=1e-9):
        raise ValueError(f"{path} was trained for another problem: its t_final is {fp['t_final']:g}, the configured one {float(t_final):g}")
    network = kind(final_cost, lam=fp["lam"], t_final=fp["t_final"], dtype=dtype, device=device, **arch)
    try:
        check_compatible(network=network, final_cost=final_cost, dynamics=dynamics, noise=noise, running_cost=running_cost)
    except TypeError as err:
        built = "" if dtype == saved_dtype else f", loaded as {dtype}"
        raise TypeError(f"{path} holds a {saved_dtype} network{built}, which does not match the configured problem: {err} "
                        "(configure the problem in the network's dtype and device, or pass dtype= and device= to load it in the problem's)") from None
    network.load_state_dict(payload["state_dict"])
    # The saved probes carry the saved dtype's rounding, these the load dtype's: the coarser one's tolerance bounds both.
    coarser = torch.float32 if torch.float32 in (saved_dtype, dtype) else torch.float64
    differs = fingerprint_mismatch(fp, problem_fingerprint(network, dynamics, noise, running_cost), coarser)
    if differs is not None:
        raise ValueError(f"{path} was trained for another problem: its {differs}")
    return network
