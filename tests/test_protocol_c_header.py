"""The generated C header compiles (C99, -Werror) and agrees with the Python codec on every vector."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

import firmware_protocol as fp
from firmware_protocol import c_header, vectors
from firmware_protocol.schema import MESSAGES, Field, MessageSpec

CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
pytestmark = pytest.mark.skipif(
    CC is None, reason="no C compiler (cc, gcc or clang) on PATH: C header not compiled"
)


def _c_print(f: Field, expr: str, label: str) -> str:
    if f.is_text:
        return f'    printf(" {label}=%.*s", textlen({expr}, {f.size}), {expr});'
    if f.code == "f":
        return f'    printf(" {label}=%.9g", (double){expr});'
    return f'    printf(" {label}=%llu", (unsigned long long){expr});'


def _printer(spec: MessageSpec) -> str:
    """A C function printing a message's fields: those the frame's minor version has."""
    name = spec.name.lower()
    lines = [f"static void print_{name}(const gzp_{name}_t *m, unsigned minor)", "{", "    (void)minor;"]
    for f in spec.fields:
        line = _c_print(f, f"m->{f.name}", f.name)
        lines.append(f"    if (minor >= {f.since})" + line[3:] if f.since else line)
    g, b = spec.group, spec.blob
    if g:
        lines.append(f'    printf(" {g.count_field}=%u", (unsigned)m->{g.count_field});')
        lines.append(f"    for (unsigned i = 0; i < m->{g.count_field}; i++) {{")
        for f in g.fields:
            lines.append(
                f'        printf(" {g.name}[%u].{f.name}=%llu", i,'
                f" (unsigned long long)m->{g.name}[i].{f.name});"
            )
        lines.append("    }")
    if b:
        lines.append(f'    printf(" {b.length_field}=%u {b.name}=", (unsigned)m->{b.length_field});')
        lines.append(
            f'    for (unsigned i = 0; i < m->{b.length_field}; i++) printf("%02x", m->{b.name}[i]);'
        )
    if not (spec.fields or g or b):
        lines.append("    (void)m;")
    lines.append("}")
    return "\n".join(lines)


def _py_line(f: Field, value: object, label: str) -> str:
    if f.code == "f":
        return f" {label}={value:.9g}"
    return f" {label}={value}"


def _expected(msg: fp.Message) -> str:
    spec = fp.spec_for(msg.type)
    out = "".join(_py_line(f, msg[f.name], f.name) for f in spec.fields_for(msg.version[1]))
    if spec.group:
        items = msg[spec.group.name]
        out += f" {spec.group.count_field}={len(items)}"
        for i, item in enumerate(items):
            out += "".join(f" {spec.group.name}[{i}].{f.name}={item[f.name]}" for f in spec.group.fields)
    if spec.blob:
        blob = msg[spec.blob.name]
        out += f" {spec.blob.length_field}={len(blob)} {spec.blob.name}={blob.hex()}"
    return out


def _c_bytes(data: bytes) -> str:
    return "{" + ",".join(str(b) for b in data) + "}"


def _program(valid: list[dict], invalid: list[dict]) -> str:
    cases = []
    for kind, items in (("valid", valid), ("invalid", invalid)):
        for i, v in enumerate(items):
            cases.append(f"static const uint8_t {kind}_{i}[] = {_c_bytes(bytes.fromhex(v['wire']))};")
    table = [f'    {{"{v["name"]}", valid_{i}, sizeof valid_{i}, 1}},' for i, v in enumerate(valid)]
    table += [f'    {{"{v["name"]}", invalid_{i}, sizeof invalid_{i}, 0}},' for i, v in enumerate(invalid)]
    naks = ", ".join(f'"{c.name}"' for c in fp.NakCode)
    cases_switch = "\n".join(
        f"    case GZP_TYPE_{s.name}: print_{s.name.lower()}(&m->{s.name.lower()}, minor); break;"
        for s in MESSAGES
    )
    return f"""
#include <stdio.h>
#include "gazeloop_protocol.h"

static int textlen(const char *s, int n) {{ int k = 0; while (k < n && s[k]) k++; return k; }}
static const char *nak_name(int c) {{ static const char *n[] = {{"OK", {naks}}}; return n[c]; }}

{chr(10).join(_printer(s) for s in MESSAGES)}

static void print_message(uint8_t type, const gzp_message_t *m, unsigned minor)
{{
    switch (type) {{
{cases_switch}
    default: break;
    }}
}}

{chr(10).join(cases)}
static const struct {{ const char *name; const uint8_t *wire; size_t n; int valid; }} cases[] = {{
{chr(10).join(table)}
}};

int main(void)
{{
    for (size_t k = 0; k < sizeof cases / sizeof cases[0]; k++) {{
        uint8_t frame[GZP_MAX_FRAME_BYTES], payload[GZP_MAX_PAYLOAD_BYTES], wire[GZP_MAX_ENCODED_BYTES + 1];
        gzp_header_t h;
        gzp_message_t m;
        const uint8_t *p = NULL;
        size_t len = 0;
        int rc = gzp_frame_decode(cases[k].wire, cases[k].n - 1, frame, &h, &p, &len);
        if (rc == 0)
            rc = gzp_unpack(h.type, &m, p, len, h.version & 0x0F);
        if (!cases[k].valid) {{
            printf("%s %s\\n", cases[k].name, rc ? nak_name(rc) : "accept");
            continue;
        }}
        if (rc) {{
            printf("%s FAILED %s\\n", cases[k].name, nak_name(rc));
            continue;
        }}
        printf("%s type=%u seq=%u time=%llu", cases[k].name, h.type, h.seq, (unsigned long long)h.time_us);
        print_message(h.type, &m, h.version & 0x0F);
        if ((h.version & 0x0F) < GZP_VERSION_MINOR) {{
            printf(" reencode=older\\n"); /* a sender packs its own version's layout only */
            continue;
        }}
        int n = gzp_pack(h.type, &m, payload);
        size_t w = n < 0 ? 0 : gzp_frame_encode(&h, payload, (size_t)n, wire);
        int same = w == cases[k].n && memcmp(wire, cases[k].wire, w) == 0;
        printf(" reencode=%s\\n", same ? "ok" : "FAIL");
    }}
    return 0;
}}
"""


def test_c_header_round_trips_every_vector(tmp_path: Path) -> None:
    data = json.loads(vectors.VECTORS_PATH.read_text(encoding="utf-8"))
    (tmp_path / "gazeloop_protocol.h").write_text(c_header.generate(), encoding="utf-8")
    (tmp_path / "roundtrip.c").write_text(_program(data["valid"], data["invalid"]), encoding="utf-8")
    exe = tmp_path / "roundtrip"
    flags = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2"]
    build = subprocess.run(
        [CC, *flags, "-o", str(exe), str(tmp_path / "roundtrip.c")], capture_output=True, text=True
    )
    assert build.returncode == 0, build.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30, check=True)
    expected = []
    for name, msg in vectors.vectors():
        head = f"{name} type={int(msg.type)} seq={msg.seq} time={msg.device_time_us}"
        reencode = "ok" if msg.version == fp.PROTOCOL_VERSION else "older"
        expected.append(head + _expected(msg) + f" reencode={reencode}")
    expected += [f"{v['name']} {v['expect']}" for v in data["invalid"]]
    assert run.stdout.splitlines() == expected


def test_c_header_is_included_twice_without_error(tmp_path: Path) -> None:
    (tmp_path / "gazeloop_protocol.h").write_text(c_header.generate(), encoding="utf-8")
    src = tmp_path / "twice.c"
    src.write_text(
        '#include "gazeloop_protocol.h"\n#include "gazeloop_protocol.h"\nint main(void) { return 0; }\n'
    )
    build = subprocess.run(
        [CC, "-std=c99", "-Wall", "-Werror", "-c", "-o", str(tmp_path / "t.o"), str(src)],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr
