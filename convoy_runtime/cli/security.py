"""``convoy certs``: the fleet CA, node certificates and the router's access-control list.

Registered on the ``convoy`` app when :mod:`convoy_runtime.cli.main` imports it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from convoy_runtime.cli.app import SETUP, app, fail
from convoy_runtime.engine.errors import ConvoyError

certs_app = typer.Typer(
    help=(
        "Secure mode: a fleet CA, one certificate per node (CN = node name) and the router's "
        "default-deny access-control list.\n\n"
        "  convoy certs init --fleet lab\n\n"
        "  convoy certs issue router --role router --host 192.168.1.10\n\n"
        "  convoy certs issue r0            # one per robot\n\n"
        "  convoy certs issue laptop --role operator\n\n"
        "  convoy certs acl --fleet lab --robots r0,r1,r2 --operators laptop"
    ),
    no_args_is_help=True,
)
app.add_typer(certs_app, name="certs", rich_help_panel=SETUP)

_DIR_HELP = "Directory of the fleet CA and the certificates."


def _names(value: str) -> list[str]:
    return [n.strip() for n in value.split(",") if n.strip()]


@certs_app.command("init")
def certs_init(
    directory: Annotated[Path, typer.Option("--dir", help=_DIR_HELP)] = Path("certs"),
    fleet: Annotated[str, typer.Option(help="Fleet id (written into the CA's name).")] = "demo",
    days: Annotated[int, typer.Option(min=1, help="Validity in days.")] = 3650,
    force: Annotated[bool, typer.Option(help="Replace an existing CA.")] = False,
) -> None:
    """Create the fleet CA: ca.pem (give to every node) and ca.key (keep it on this machine).

    Example: convoy certs init --dir certs --fleet lab
    """
    from convoy_runtime.tools.security import init_ca

    try:
        path = init_ca(directory, fleet=fleet, days=days, force=force)
    except ConvoyError as exc:
        fail(str(exc))
    typer.echo(f"fleet CA for {fleet!r}: {path} (private key {directory / 'ca.key'}, mode 0600)")


@certs_app.command("issue")
def certs_issue(
    name: Annotated[str, typer.Argument(help="Node name = certificate CN (robot id for robots).")],
    role: Annotated[
        str, typer.Option(help="robot, offboard, operator, router or world.")
    ] = "robot",
    directory: Annotated[Path, typer.Option("--dir", help=_DIR_HELP)] = Path("certs"),
    host: Annotated[
        list[str] | None,
        typer.Option(help="A DNS name or IP the node is reached at (routers; repeatable)."),
    ] = None,
    days: Annotated[int, typer.Option(min=1, help="Validity in days.")] = 825,
    force: Annotated[bool, typer.Option(help="Replace an existing certificate.")] = False,
) -> None:
    """Create NAME.key and NAME.pem signed by the fleet CA.

    Example: convoy certs issue router --role router --host 192.168.1.10 --host convoy-laptop
    """
    from convoy_runtime.tools.security import CertRole, issue_cert

    try:
        chosen = CertRole(role)
    except ValueError:
        fail(f"unknown role {role!r}; choose one of {', '.join(r.value for r in CertRole)}")
    try:
        files = issue_cert(directory, name, role=chosen, hosts=host or (), days=days, force=force)
    except ConvoyError as exc:
        fail(str(exc))
    typer.echo(f"{chosen.value} {name!r}: {files.cert_file} and {files.key_file} "
               f"(copy these and {files.ca_file} to the node)")


@certs_app.command("acl")
def certs_acl(
    fleet: Annotated[str, typer.Option(help="Fleet id.")],
    robots: Annotated[str, typer.Option(help="Robot ids, comma separated: r0,r1,r2.")],
    offboard: Annotated[str, typer.Option(help="Offboard-service names, comma separated.")] = (
        "offboard"),
    operators: Annotated[str, typer.Option(help="Operator names, comma separated.")] = (
        "operator"),
    world: Annotated[
        str, typer.Option(help="World-simulator names (simulation only; default none).")
    ] = "",
    out: Annotated[Path, typer.Option(help="Where to write the JSON.")] = Path("router-acl.json"),
) -> None:
    """Write the router's default-deny access-control JSON for a fleet.

    A name left out can connect (its certificate is valid) but do nothing: that is how a node
    is revoked. Point the router's [zenoh] access_control_file at the file and restart it.

    Example: convoy certs acl --fleet lab --robots r0,r1,r2,r3,r4 --operators laptop
    """
    from convoy_runtime.tools.security import build_acl, write_acl

    try:
        acl = build_acl(fleet, _names(robots), offboard=_names(offboard),
                        operators=_names(operators), world=_names(world))
    except ConvoyError as exc:
        fail(str(exc))
    write_acl(out, acl)
    typer.echo(f"{out}: {len(acl['subjects'])} identities, {len(acl['rules'])} allow rules, "
               "default deny")


@certs_app.command("list")
def certs_list(
    directory: Annotated[Path, typer.Option("--dir", help=_DIR_HELP)] = Path("certs"),
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """List the certificates in the directory: name, role, expiry, hosts, signed by the CA.

    Example: convoy certs list --dir certs
    """
    from convoy_runtime.tools.security import list_certs

    if not directory.is_dir():
        fail(f"{directory} is not a directory")
    try:
        certs = list_certs(directory)
    except ConvoyError as exc:
        fail(str(exc))
    if as_json:
        typer.echo(json.dumps([{
            "name": c.name, "role": c.role, "fleet": c.fleet, "path": str(c.path),
            "not_after": c.not_after.isoformat(), "hosts": list(c.hosts), "sha256": c.sha256,
            "signed_by_fleet_ca": c.signed_by_fleet_ca,
        } for c in certs], indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"certificates in {directory}")
    for col in ("name", "role", "fleet", "expires", "hosts", "fleet CA"):
        table.add_column(col)
    for c in certs:
        table.add_row(c.name, c.role, c.fleet, f"{c.not_after:%Y-%m-%d}", ", ".join(c.hosts),
                      "yes" if c.signed_by_fleet_ca else "[red]NO[/]")
    Console().print(table)
