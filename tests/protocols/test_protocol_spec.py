"""The written spec (protocols/README.md) lists every key of the key table with its QoS."""

from __future__ import annotations

from pathlib import Path

from protocols.keys import KEYS, KeySpec

SPEC = Path(__file__).resolve().parents[2] / "protocols" / "README.md"


def _row_key(spec: KeySpec) -> str:
    if spec.scope == "robot":
        return f"`convoy/@v1/<fleet>/<robot>/{spec.subject}`"
    return f"`convoy/@v1/<fleet>/{spec.subject}`"


def test_every_key_is_in_the_spec_with_its_qos() -> None:
    rows = {line.split("|")[1].strip(): line for line in SPEC.read_text().splitlines()
            if line.startswith("| `convoy/")}
    for spec in KEYS:
        key = _row_key(spec)
        assert key in rows, f"{key} is missing from protocols/README.md"
        cells = [c.strip() for c in rows[key].split("|")[1:-1]]
        q = spec.qos
        qos = (f"{q.reliability.value}, {q.priority.name}, {q.congestion.value}"
               f"{', express' if q.express else ''}")
        assert cells[1] == spec.payload, (key, cells[1])
        assert cells[3] == qos, (key, cells[3], qos)
    assert len(rows) == len(KEYS), sorted(set(rows) - {_row_key(s) for s in KEYS})
