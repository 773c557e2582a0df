"""SPEC.md, the clause list and the test vectors agree with the code that generates them."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import firmware_protocol as fp
from firmware_protocol import c_header, spec, vectors
from firmware_protocol.clauses import CLAUSES, SECTIONS, clause


def test_spec_generated_regions_are_up_to_date() -> None:
    text = spec.SPEC_PATH.read_text(encoding="utf-8")
    assert spec.stale_regions(text) == [], "run: python -m firmware_protocol.spec"
    assert spec.render(text) == text


def test_spec_states_every_clause_once_and_no_other() -> None:
    text = spec.SPEC_PATH.read_text(encoding="utf-8")
    stated = re.findall(r"^- \*\*(C\d+\.\d+) ", text, flags=re.M)
    assert stated == [c.id for c in CLAUSES]
    referenced = set(re.findall(r"\bC\d+\.\d+\b", text))
    assert referenced <= {c.id for c in CLAUSES}, referenced - {c.id for c in CLAUSES}


def test_clauses_are_numbered_per_section_and_findable() -> None:
    assert {int(c.id[1:].split(".")[0]) for c in CLAUSES} == set(SECTIONS)
    assert clause("C7.3").title == "TIME_PONG"
    assert all(isinstance(c, tuple) and len(c) == 3 for c in CLAUSES)
    assert all(c.text.endswith(".") or c.text.endswith(")") for c in CLAUSES)


def test_spec_has_a_layout_table_for_every_message() -> None:
    text = spec.SPEC_PATH.read_text(encoding="utf-8")
    for s in fp.MESSAGES:
        assert f"### 0x{int(s.type):02X} {s.name} " in text


def test_a_stale_region_is_detected() -> None:
    text = spec.SPEC_PATH.read_text(encoding="utf-8").replace(
        "| 0 | 1 | threshold |", "| 0 | 2 | threshold |"
    )
    assert spec.stale_regions(text) == ["messages"]


def test_vectors_file_equals_the_generated_vectors() -> None:
    assert vectors.VECTORS_PATH.read_text(encoding="utf-8") == vectors.dumps(), (
        "run: python -m firmware_protocol.vectors"
    )


def test_every_vector_decodes_to_its_listed_fields() -> None:
    data = json.loads(vectors.VECTORS_PATH.read_text(encoding="utf-8"))
    assert data["protocol_version"] == "1.1"
    for v in data["valid"]:
        wire = bytes.fromhex(v["wire"])
        msg = fp.decode_frame(wire[:-1])
        assert msg.type.name == v["type"] and msg.seq == v["seq"] and msg.device_time_us == v["time_us"]
        assert {k: vectors.json_value(x) for k, x in msg.fields.items()} == v["fields"]
        assert fp.encode_frame(msg).hex() == v["frame"]
    for v in data["invalid"]:
        assert vectors.check_invalid(bytes.fromhex(v["wire"])) == v["expect"], v["name"]
    assert {v["expect"] for v in data["invalid"]} >= {c.name for c in fp.NakCode} - {"BAD_STATE", "BUSY"}


def test_spec_prints_the_same_reference_routines_as_the_header() -> None:
    text = spec.SPEC_PATH.read_text(encoding="utf-8")
    header = c_header.generate()
    assert c_header.CRC_C in text and c_header.CRC_C in header
    assert c_header.COBS_C in text and c_header.COBS_C in header


def test_the_package_is_self_contained_and_vendorable(tmp_path: Path) -> None:
    """Copied alone into an empty directory it imports and works, with the standard library only."""
    shutil.copytree(Path(fp.__file__).parent, tmp_path / "firmware_protocol")
    # -I -S: no site-packages, so no editable install's import hook can hand back the
    # repository's copy; the copy's folder is the only place to import it from.
    code = (
        f"import sys; sys.path.insert(0, {str(tmp_path)!r}); "
        "import firmware_protocol as fp; "
        f"assert fp.__file__.startswith({str(tmp_path)!r}), fp.__file__; "
        "assert fp.decode_frame(fp.encode(fp.message('START'))[:-1]).name == 'START'; "
        "from firmware_protocol import spec, vectors; "
        "assert vectors.VECTORS_PATH.read_text(encoding='utf-8') == vectors.dumps(); "
        "assert spec.stale_regions(spec.SPEC_PATH.read_text(encoding='utf-8')) == []; "
        "others = ('drivers', 'runtime', 'sim_backends', 'benchmarks', 'numpy'); "
        "bad = [m for m in sys.modules if m.split('.')[0] in others]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-I", "-S", "-c", code], cwd=tmp_path, check=True, capture_output=True)


def test_payload_sizes_read_as_english_and_name_the_older_layouts() -> None:
    assert spec._payload_size(fp.spec_for("REACQUIRE")) == "1 byte"
    assert spec._payload_size(fp.spec_for("STATUS")) == "45 bytes (21 bytes in 1.0)"
    assert spec._payload_size(fp.spec_for("CAPABILITIES")) == "49 bytes (47 bytes in 1.0)"
    text = spec.SPEC_PATH.read_text(encoding="utf-8")
    assert "Payload: 1 bytes" not in text
    assert "| window_count | u8 |  | number of windows, 1 .. 4 |" in text


def test_the_changelog_lists_each_resolution_and_its_kind() -> None:
    text = spec.SPEC_PATH.read_text(encoding="utf-8")
    changes = text[text.index("## 10. Changes") :]
    rows = re.findall(r"^\| (\d+) \| .* \| ([^|]+) \|$", changes, flags=re.M)
    assert [int(n) for n, _ in rows] == list(range(1, 15))
    assert {kind.split(" (")[0] for _, kind in rows} == {"clarification", "1.1 change"}
    assert text.startswith(
        f"# The CPV wire protocol, version {fp.PROTOCOL_VERSION[0]}.{fp.PROTOCOL_VERSION[1]}\n"
    )
