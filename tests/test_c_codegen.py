"""C for real firmware, as `hil codegen DIR` writes it: `cantools generate_c_source --use-round`
on the DBC and the E2E routine of firmware_sim/c/, compiled with cc. Packing a frame in C gives
the bytes the Python codec gives, for every message, from raw values and from physical values
through the generated `_encode`; the C check accepts and rejects what the Python codec does."""

from __future__ import annotations

import random
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest
from cantools.database.can.c_source import camel_to_snake_case

from hil.bus.codec import DEFAULT_DBC_PATH, Codec, crc8_profile2, load_database

ROOT = Path(__file__).resolve().parents[1]
DB = "ehs_hil"
STATUS = {0: None, 2: "bad_crc", 3: "counter_repeat", 4: "counter_gap"}  # e2e_p2_status -> codec reason

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler (cc)")


def _frames(db, rng):
    """Per message, three frames of random in-range raw values: (message, [{signal: raw}])."""
    out = []
    for msg in db.messages:
        frames = []
        for k in range(3):
            raw = {}
            for sig in msg.signals:
                if sig.name == "E2E_CRC":
                    raw[sig.name] = 0
                elif sig.name == "E2E_Counter":
                    raw[sig.name] = k
                else:
                    lo = round((sig.minimum - sig.offset) / sig.scale) if sig.minimum is not None else 0
                    hi = round((sig.maximum - sig.offset) / sig.scale) if sig.maximum is not None else 1
                    raw[sig.name] = rng.randint(min(lo, hi), max(lo, hi))
            frames.append(raw)
        out.append((msg, frames))
    return out


def _harness(db, frames, codec: Codec, sequence) -> str:
    lines = ['#include <stdio.h>', f'#include "{DB}.h"', '#include "e2e_profile2.h"', "int main(void) {",
             "    uint8_t d[8];"]
    for msg, raws in frames:
        m = camel_to_snake_case(msg.name)
        for raw in raws:
            lines.append("    {")
            lines.append(f"        struct {DB}_{m}_t s;")
            lines.append(f"        {DB}_{m}_init(&s);")
            for name, value in raw.items():
                lines.append(f"        s.{camel_to_snake_case(name)} = {value};")
            lines.append(f"        int n = {DB}_{m}_pack(d, &s, sizeof d);")
            lines.append(f"        e2e_p2_protect(d, (size_t)n, {codec.data_id(msg.name)}, {raw['E2E_Counter']});")
            lines.append('        for (int i = 0; i < n; i++) printf("%02x", d[i]);')
            lines.append('        printf("\\n");')
            lines.append("    }")
    lines.append("    e2e_p2_state st; e2e_p2_init(&st);")
    for data, data_id, max_delta in sequence:
        init = ", ".join(str(b) for b in data)
        lines.append(f"    {{ const uint8_t f[] = {{{init}}}; printf(\"s%d\\n\", "
                     f"(int)e2e_p2_check(&st, f, sizeof f, {data_id}, {max_delta})); }}")
    lines += ["    return 0;", "}"]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("c") / "firmware"
    r = subprocess.run([sys.executable, "-m", "hil", "codegen", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    names = [f"{DB}.h", f"{DB}.c", "e2e_profile2.h", "e2e_profile2.c", f"{DB}.dbc"]
    assert r.stdout.split() == [w for n in names for w in ("wrote", str(out / n))]
    assert (out / f"{DB}.dbc").read_bytes() == DEFAULT_DBC_PATH.read_bytes()
    assert (out / "e2e_profile2.c").read_bytes() == (ROOT / "firmware_sim" / "c" / "e2e_profile2.c").read_bytes()
    return out


def _compile_and_run(built, tmp_path, source: str) -> list[str]:
    src = tmp_path / "harness.c"
    src.write_text(source)
    exe = tmp_path / "harness"
    cc = subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", f"-I{built}", str(src),
                         str(built / f"{DB}.c"), str(built / "e2e_profile2.c"), "-o", str(exe), "-lm"],
                        capture_output=True, text=True)
    assert cc.returncode == 0, cc.stderr
    return subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()


def test_c_packs_every_message_as_the_python_codec(built, tmp_path):
    db = load_database()
    rng = random.Random(11)
    frames = _frames(db, rng)
    ids = Codec("Plant")
    # the E2E check: the ValveCommand stream as the plant receives it, with a repeat, a gap, a
    # re-synchronisation and a corrupt CRC
    sender = Codec("Controller")
    base = bytearray(sender.encode("ValveCommand", {"ValveVoltage": 1.25, "SensorCounter": 3}).data)
    sequence, counters = [], [0, 1, 2, 2, 3, 9, 10, 11, 11, 12, 4]
    data_id, max_delta = ids.data_id("ValveCommand"), ids.max_delta("ValveCommand")
    for i, c in enumerate(counters):
        d = bytearray(base)
        d[1] = (d[1] & 0xF0) | c
        d[0] = crc8_profile2(d, data_id)
        if i == len(counters) - 1:
            d[0] ^= 0x01  # corrupt
        sequence.append((bytes(d), data_id, max_delta))
    lines = _compile_and_run(built, tmp_path, _harness(db, frames, ids, sequence))
    packed, statuses = [x for x in lines if not x.startswith("s")], [int(x[1:]) for x in lines if x.startswith("s")]

    # the same frames from the Python codec: physical values, its own counter and CRC
    expected = []
    for msg, raws in frames:
        codec = Codec("Plant" if msg.senders == ["Plant"] else "Controller")
        for raw in raws:
            phys = {s.name: raw[s.name] * s.scale + s.offset for s in msg.signals if not s.name.startswith("E2E_")}
            expected.append(codec.encode(msg.name, phys).data.hex())
    assert len(packed) == len(expected) == 3 * len(db.messages)
    assert packed == expected

    receiver = Codec("Plant")
    reasons = []
    for data, _, _ in sequence:
        before = receiver.stats.as_dict()
        ok = receiver.decode(can.Message(arbitration_id=0x100, data=data, is_extended_id=False)) is not None
        after = receiver.stats.as_dict()
        reasons.append(None if ok else next(k for k in STATUS.values() if k and after[k] != before[k]))
    assert [STATUS[s] for s in statuses] == reasons
    assert reasons == [None, None, None, "counter_repeat", None, "counter_gap", None, None, "counter_repeat", None,
                       "bad_crc"]


def test_c_encodes_physical_values_as_the_python_codec(built, tmp_path):
    """With --use-round, a value through the generated _encode packs to the codec's bytes (without
    it, _encode truncates toward zero and every other value lands one step off)."""
    db = load_database()
    rng = random.Random(5)
    lines = ['#include <stdio.h>', f'#include "{DB}.h"', '#include "e2e_profile2.h"', "int main(void) {",
             "    uint8_t d[8];"]
    expected = []
    for msg in db.messages:
        node = "Plant" if msg.senders == ["Plant"] else "Controller"
        codec = Codec(node)
        m = camel_to_snake_case(msg.name)
        for k in range(20):
            phys = {}
            for sig in msg.signals:
                if sig.name.startswith("E2E_"):
                    continue
                if sig.scale == 1 and sig.offset == 0:  # counters and enumerations: whole numbers
                    phys[sig.name] = rng.randint(int(sig.minimum), int(sig.maximum))
                else:  # well inside the range: the codec clamps at its ends, the generated code does not
                    phys[sig.name] = rng.uniform(0.99 * sig.minimum, 0.99 * sig.maximum)
            lines += ["    {", f"        struct {DB}_{m}_t s;", f"        {DB}_{m}_init(&s);"]
            for name, value in phys.items():
                sn = camel_to_snake_case(name)
                lines.append(f"        s.{sn} = {DB}_{m}_{sn}_encode({value!r});")
            lines += [f"        s.{camel_to_snake_case('E2E_Counter')} = {k % 16};",
                      f"        int n = {DB}_{m}_pack(d, &s, sizeof d);",
                      f"        e2e_p2_protect(d, (size_t)n, {codec.data_id(msg.name)}, {k % 16});",
                      '        for (int i = 0; i < n; i++) printf("%02x", d[i]);', '        printf("\\n");', "    }"]
            expected.append((msg.name, phys, codec))
    lines += ["    return 0;", "}"]
    packed = _compile_and_run(built, tmp_path, "\n".join(lines) + "\n")
    want = [codec.encode(name, phys).data.hex() for name, phys, codec in expected]
    assert len(packed) == len(want) == 20 * len(db.messages)
    assert packed == want


def test_codegen_refuses_a_missing_dbc(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hil", "codegen", str(tmp_path / "out"), "--dbc",
                        str(tmp_path / "none.dbc")], capture_output=True, text=True)
    assert r.returncode == 1 and r.stderr == f"error: DBC file not found: {tmp_path / 'none.dbc'}\n"
    assert not (tmp_path / "out").exists()
