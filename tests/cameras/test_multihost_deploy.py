"""The camera PCs' deploy files as they stand: the systemd unit runs a command the CLI accepts, stops with
the signal that disconnects cleanly and comes back; the install guide's firewall range covers the RTPS ports
it states for the booth's domain; booth.toml's [hosts] example loads."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

from cameras.booth_config import parse_booth_config
from cameras.dds import check_domain
from service.cli import build_parser

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
UNIT = DEPLOY / "booth-camera-host@.service"


def _unit() -> dict[str, str]:
    lines = [line for line in UNIT.read_text().splitlines() if "=" in line and not line.startswith("#")]
    return dict(line.split("=", 1) for line in lines)


def test_the_camera_host_unit_serves_this_pcs_cameras_on_its_instances_domain() -> None:
    unit = _unit()
    words = shlex.split(unit["ExecStart"].replace("%i", "42"))
    args = build_parser().parse_args(words[words.index(next(w for w in words if w.endswith("booth"))) + 1:])

    assert args.command == "camera-host" and args.devices and args.domain == check_domain(42)
    assert args.booth == "/etc/booth/booth.toml" and args.playback is None
    assert unit["KillSignal"] == "SIGTERM", "SIGTERM broadcasts the cameras' disconnect"
    assert unit["Restart"] == "always" and unit["User"] == "booth" and "network-online.target" in unit["Wants"]


def _ports(domain: int, participants: int) -> set[int]:
    """FastDDS's RTPS ports (defaults PB 7400, DG 250, PG 2, d0 0, d1 10, d2 1, d3 11) of ``participants``."""
    base = 7400 + 250 * domain
    return {base, base + 1} | {base + offset + 2 * p for p in range(participants) for offset in (10, 11)}


def test_the_guides_firewall_range_covers_the_booths_rtps_ports() -> None:
    guide = (DEPLOY / "INSTALL.md").read_text()
    section = guide[guide.index("## 8. A booth across several PCs"):]
    low, high = map(int, re.search(r"ufw allow proto udp from \S+ to any port (\d+):(\d+)", section).groups())
    domain = int(re.search(r"booth-camera-host@(\d+)\.service", section).group(1))

    assert f"dds_domain = {domain}" in section and f"for domain {domain}, UDP {low}-{high}" in section
    assert _ports(domain, participants=5) <= set(range(low, high + 1)), "the service PC runs up to five participants"
    assert low == 7400 + 250 * domain


def test_the_guides_hosts_table_and_the_examples_load() -> None:
    guide = (DEPLOY / "INSTALL.md").read_text()
    table = re.search(r"```toml\n(\[hosts\].*?)```", guide, flags=re.DOTALL).group(1)
    example = (DEPLOY / "booth.example.toml").read_text()
    commented = "\n".join(line.removeprefix("# ") for line in example.splitlines() if line.startswith("# [hosts]")
                          or re.match(r"# pillar-\d", line))
    for hosts in (tomllib.loads(table)["hosts"], tomllib.loads(commented)["hosts"]):
        booth = tomllib.loads(example) | {"hosts": hosts}
        parsed = parse_booth_config(booth)
        assert parsed.host_of("213622070201") == "pillar-1" and parsed.host_of("213622070302") == "pillar-2"
