"""Fuzz target ``cia402``: what a CiA 402 drive sends, decoded as the head driver decodes it.

* EMCY payloads (``drivers.cia402.emcy.Emcy.decode`` and ``text``): random lengths 0..12 and
  bytes, codes biased to the named ones and their neighbours.  The contract: ``ValueError``
  exactly for payloads shorter than 3 bytes; otherwise the code, register and 5 manufacturer
  bytes the payload holds (zero-padded) and a one-line text.
* Every error code (``describe_error_code``, 2^16) and error register (2^8): a name, one line.
* Every statusword (2^16), as TPDO1 carries it: ``decode_statusword`` gives a ``State`` or None,
  and ``next_command`` toward each goal a controlword (0..0xFFFF) or None, never an exception.

The sweeps are exhaustive; ``--cia402-frames`` counts the random EMCY payloads.
"""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Any

from benchmarks.fuzz_common import ContractViolation, Deadline, Findings, InputTimeout, input_rng
from drivers.cia402 import statemachine as sm
from drivers.cia402.emcy import ERROR_CODES, Emcy, describe_error_code, describe_error_register

TARGET = "cia402"
_NAMED = sorted(ERROR_CODES)


def emcy_payload(rng: random.Random) -> bytes:
    n = rng.choice((0, 1, 2, 3, 4, 5, 7, 8, 8, 8, 9, 12))
    data = bytearray(rng.randbytes(n))
    if n >= 2 and rng.random() < 0.6:
        code = rng.choice(_NAMED) + rng.choice((0, 0, 1, 0xF, 0x10, 0xFF))
        data[0:2] = (code & 0xFFFF).to_bytes(2, "little")
    return bytes(data)


def check_emcy(data: bytes) -> None:
    """Decode ``data`` as the head does; ``ContractViolation`` where the result is not as documented."""
    try:
        emcy = Emcy.decode(data)
    except ValueError:
        if len(data) >= 3:
            raise
        return
    if len(data) < 3:
        raise ContractViolation("an EMCY shorter than 3 bytes was decoded")
    if (emcy.code, emcy.register, emcy.manufacturer) != (
        data[0] | data[1] << 8,
        data[2],
        bytes(data[3:8]).ljust(5, b"\0"),
    ):
        raise ContractViolation("an EMCY decoded to other fields than its bytes hold")
    if "\n" in emcy.text():
        raise ContractViolation("an EMCY's text spans lines")


def _sweep_codes() -> None:
    for code in range(1 << 16):
        if not describe_error_code(code) or "\n" in describe_error_code(code):
            raise ContractViolation(f"error code 0x{code:04X} has no one-line name")
    for register in range(1 << 8):
        describe_error_register(register)


def _sweep_statuswords() -> None:
    for word in range(1 << 16):
        state = sm.decode_statusword(word)
        if state is not None and not isinstance(state, sm.State):
            raise ContractViolation("decode_statusword returned other than a State or None")
        for goal in sm.GOALS:
            command = sm.next_command(word, goal)
            if command is not None and not 0 <= command <= 0xFFFF:
                raise ContractViolation("next_command returned other than a controlword or None")


def run(frames: int, seed: int, out: Path | None, deadline: Deadline) -> dict[str, Any]:
    """Fuzz ``frames`` EMCY payloads and sweep every code and statusword; the report."""
    findings = Findings(TARGET, out / TARGET if out else None)
    start = time.perf_counter()
    for name, sweep, size in (
        ("codes", _sweep_codes, 1 << 16 | 1 << 8),
        ("statuswords", _sweep_statuswords, 1 << 16),
    ):
        try:
            with deadline.bound():
                sweep()
        except InputTimeout:
            findings.hang(name.encode(), ".txt", {"sweep": name})
        except Exception as err:
            findings.escape(err, name.encode(), ".txt", {"sweep": name, "size": size})
    for index in range(frames):
        data = emcy_payload(input_rng(seed, TARGET, index))
        try:
            with deadline.bound():
                check_emcy(data)
        except InputTimeout:
            findings.hang(data, ".bin", {"seed": seed, "index": index})
        except Exception as err:
            findings.escape(err, data, ".bin", {"seed": seed, "index": index})
    seconds = time.perf_counter() - start
    swept = (1 << 16) + (1 << 8) + (1 << 16)
    return {
        "inputs": frames + swept,
        "inputs_what": f"EMCY payloads, and {swept} codes, registers and statuswords swept",
        "seconds": round(seconds, 2),
        "inputs_per_s": round((frames + swept) / seconds) if seconds else None,
        "slowest_input_ms": round(deadline.slowest_s * 1e3, 2),
        **findings.as_dict(),
    }


def replay(data: bytes, meta: dict[str, Any]) -> str:
    if "sweep" in meta:
        {"codes": _sweep_codes, "statuswords": _sweep_statuswords}[meta["sweep"]]()
        return f"no escape; the {meta['sweep']} sweep passed"
    check_emcy(data)
    return "no escape"
