"""Fuzz target ``calibration``: mutated calibration files through ``load_calibration``.

Bases: one valid file of each kind (intrinsics, stereo, hand-eye, pivot), written by
``write_calibration``.  Mutations work on the parsed JSON tree (a value replaced by one of
another type, huge or non-finite numbers, integers of thousands of digits, deep nesting, keys
deleted, renamed or added, arrays of the wrong length or shape, another kind's name) or on the
text (cut short, characters changed, bytes that are not UTF-8).  The contract: a ``Calibration``
or a one-line ``ConfigurationError``, nothing else, and no hang.
"""

from __future__ import annotations

import json
import random
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.fuzz_common import ContractViolation, Deadline, Findings, InputTimeout, input_rng, scratch_dir
from drivers.errors import ConfigurationError
from drivers.geometry import CameraIntrinsics, Pose
from runtime.calibration.calibration_file import (
    KINDS,
    Calibration,
    PivotResult,
    load_calibration,
    write_calibration,
)

TARGET = "calibration"


def sample_calibrations() -> dict[str, Calibration]:
    """One valid calibration of each kind, for the mock rig's 128 x 128 cameras."""
    k1 = CameraIntrinsics(200.0, 200.0, 63.5, 63.5, 0.0, 128, 128)
    k2 = CameraIntrinsics(201.0, 199.5, 64.0, 63.0, 0.01, 128, 128)
    dist = (0.01, -0.05, 0.0, 0.0, 0.0)
    return {
        "intrinsics": Calibration(
            kind="intrinsics",
            views=18,
            rms_reprojection_px=0.07,
            intrinsics=k1,
            distortion=dist,
            intrinsics_sigma={"fx": 0.9, "fy": 0.8, "cx": 0.4, "cy": 0.45},
            created={"utc": "2026-12-18T00:00:00+00:00", "by": "benchmarks.fuzz", "source": "made up"},
        ),
        "stereo": Calibration(
            kind="stereo",
            views=15,
            rms_reprojection_px=0.08,
            intrinsics=k1,
            distortion=dist,
            intrinsics_2=k2,
            distortion_2=(0.1, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            stereo=Pose.from_euler((-0.1, 0.0, 0.0), (0.0, 0.1, 0.0)),
            stereo_sigma={"rx": 1e-3, "ry": 1e-3, "rz": 1e-3, "tx": 1e-4, "ty": 1e-4, "tz": 1e-4},
            head_angles_rad=((0.05, 0.0), (-0.05, 0.0)),
        ),
        "hand-eye": Calibration(
            kind="hand-eye",
            views=20,
            rms_reprojection_px=0.1,
            intrinsics=k1,
            distortion=dist,
            hand_eye=Pose.from_euler((0.01, -0.02, 0.015), (0.02, -0.03, 0.05)),
            motion_spread_rad=(0.21, 0.26),
        ),
        "pivot": Calibration(
            kind="pivot",
            views=12,
            pivot=PivotResult(np.array([0.0, 0.0, 0.1]), np.array([0.2, 0.0, 0.8]), 1e-4, 0.3),
        ),
    }


# ---------------------------------------------------------------- mutations

_HUGE_TEXT = ("1" * 5000, "-" + "9" * 4400, "1e99999", "-1e99999", "NaN", "Infinity", "-Infinity")


def json_value(rng: random.Random, depth: int = 0) -> Any:
    """A random JSON value of any type (what ``json.dumps`` can write, NaN and infinities included)."""
    op = rng.randrange(12 if depth < 3 else 9)
    if op == 0:
        return rng.choice((0, 1, -1, 2**31, 2**63, -(2**63) - 1, 10**30, 10**400, rng.randrange(-1000, 1000)))
    if op == 1:
        return rng.choice((0.0, -0.0, 1e308, -1e308, 5e-324, float("nan"), float("inf"), float("-inf"), 0.5))
    if op == 2:
        return rng.choice((True, False))
    if op == 3:
        return None
    if op == 4:
        return rng.choice(("", "x", "intrinsics", "stereo", "hand-eye", "pivot", "1.0", "\u0000", "\ud800"))
    if op == 5:
        return "x" * rng.choice((1000, 100_000))
    if op == 6:
        return []
    if op == 7:
        return {}
    if op == 8:
        return [rng.random() for _ in range(rng.randrange(1, 20))]
    if op == 9:
        return [json_value(rng, depth + 1) for _ in range(rng.randrange(1, 4))]
    if op == 10:
        return {rng.choice(("fx", "R", "t", "pan", "zz", "")): json_value(rng, depth + 1)}
    return [[rng.random() for _ in range(rng.randrange(1, 5))] for _ in range(rng.randrange(1, 5))]


def _nodes(tree: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Paths to every value inside ``tree`` (dict keys and list indices)."""
    out = []
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for key, value in items:
        out.append((*path, key))
        out += _nodes(value, (*path, key))
    return out


def _parent(tree: Any, path: tuple[Any, ...]) -> Any:
    for key in path[:-1]:
        tree = tree[key]
    return tree


def _deep(depth: int, inner: str = "1") -> str:
    return "[" * depth + inner + "]" * depth


def mutate_tree(rng: random.Random, tree: Any) -> str:
    """``tree`` with one structural mutation, as JSON text (some mutations only exist as text)."""
    paths = _nodes(tree)
    path = rng.choice(paths)
    parent, key = _parent(tree, path), path[-1]
    op = rng.randrange(8)
    marker = "\u2603MARK\u2603"  # replaced in the text by what json.dumps cannot write
    if op == 0:
        parent[key] = json_value(rng)
    elif op == 1 and isinstance(parent, dict):
        del parent[key]
    elif op == 1:
        parent.pop(key)
    elif op == 2 and isinstance(parent, dict):
        parent[key + rng.choice(("_", "X", " "))] = parent.pop(key)
    elif op == 2:
        parent.append(parent[key])
    elif op == 3:
        parent[key] = marker
        return json.dumps(tree, indent=2).replace(json.dumps(marker), _deep(rng.choice((50, 1000, 100_000))))
    elif op == 4:
        parent[key] = marker
        return json.dumps(tree, indent=2).replace(json.dumps(marker), rng.choice(_HUGE_TEXT))
    elif op == 5:
        tree["kind"] = rng.choice([*KINDS, "Stereo", ""])
    elif op == 6:
        tree[rng.choice(("format", "version", "views"))] = json_value(rng)
    else:
        tree[rng.choice(("unknown", "intrinsics_sigma", "stereo_sigma", "pivot", "created"))] = json_value(
            rng
        )
    return json.dumps(tree, indent=2)


def mutate_text(rng: random.Random, text: str) -> bytes:
    """``text`` cut short, with characters changed, or with bytes that are not UTF-8."""
    raw = text.encode("utf-8", "surrogatepass")
    op = rng.randrange(4)
    at = rng.randrange(len(raw) + 1)
    if op == 0:
        return raw[:at]
    if op == 1:
        return raw[:at] + bytes([rng.randrange(256)]) + raw[at + 1 :]
    if op == 2:
        return raw[:at] + rng.choice((b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x00")) + raw[at:]
    return raw[:at] + rng.choice((b"{", b"}", b"[", b",", b'"', b":", b"\\")) + raw[at:]


def calibration_input(rng: random.Random, bases: dict[str, str]) -> bytes:
    """One mutated calibration file's bytes: one to three tree mutations, then maybe text damage."""
    text = bases[rng.choice(sorted(bases))]
    for _ in range(rng.choice((1, 1, 2, 3))):
        try:
            tree = json.loads(text)
        except (ValueError, RecursionError):
            break  # an earlier mutation left text only: damage that text
        if not isinstance(tree, dict) or not _nodes(tree):
            break
        text = mutate_tree(rng, tree)
    raw = text.encode("utf-8", "surrogatepass")
    return mutate_text(rng, text) if rng.random() < 0.25 else raw


# ---------------------------------------------------------------- the contract


def check_file(path: Path, kinds: tuple[str, ...] | None) -> bool:
    """Load ``path``; True if it is a calibration, False if it was refused as the contract says."""
    try:
        cal = load_calibration(path, kinds)
    except ConfigurationError as err:
        if "\n" in str(err):
            raise ContractViolation("ConfigurationError message spans lines") from err
        return False
    if cal.kind != "pivot":
        cal.camera_matrix()
        cal.distortion_array()
    return True


def run(files: int, seed: int, out: Path | None, deadline: Deadline) -> dict[str, Any]:
    """Fuzz ``files`` calibration files; the report (see ``benchmarks.fuzz``)."""
    findings = Findings(TARGET, out / TARGET if out else None)
    accepted = 0
    start = time.perf_counter()
    with scratch_dir() as tmp:
        bases = {kind: path.read_text() for kind, path in write_samples(Path(tmp)).items()}
        path = Path(tmp) / "input.json"
        for index in range(files):
            rng = input_rng(seed, TARGET, index)
            data = calibration_input(rng, bases)
            kinds = tuple(rng.sample(KINDS, rng.randrange(1, 4))) if rng.random() < 0.2 else None
            path.write_bytes(data)
            meta = {"seed": seed, "index": index, "kinds": kinds}
            try:
                with deadline.bound():
                    accepted += check_file(path, kinds)
            except InputTimeout:
                findings.hang(data, ".json", meta)
            except Exception as err:
                findings.escape(err, data, ".json", meta)
    seconds = time.perf_counter() - start
    return {
        "inputs": files,
        "inputs_what": "calibration files",
        "accepted": accepted,
        "seconds": round(seconds, 2),
        "inputs_per_s": round(files / seconds) if seconds else None,
        "slowest_input_ms": round(deadline.slowest_s * 1e3, 2),
        **findings.as_dict(),
    }


def replay(data: bytes, meta: dict[str, Any]) -> str:
    with scratch_dir() as tmp:
        path = Path(tmp) / "input.json"
        path.write_bytes(data)
        kinds = tuple(meta["kinds"]) if meta.get("kinds") else None
        return "no escape; " + ("accepted" if check_file(path, kinds) else "refused with a one-line error")


def write_samples(folder: Path) -> dict[str, Path]:
    """Write the sample calibrations into ``folder``; their paths by kind."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for kind, cal in sample_calibrations().items():
        paths[kind] = folder / f"{kind}.json"
        write_calibration(paths[kind], cal)
    return paths
