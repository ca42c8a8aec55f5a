"""``powerbeam security acl``: a node's Zenoh config with the rig's access control (protocol/security.py)."""

from __future__ import annotations

import json

import click

from protocol import security as sec

_ROLE_OPTIONS = [(role, kind) for role in sec.ROLES for kind in ("cn", "user")]


@click.group("security")
def security_group() -> None:
    """Generate Zenoh security settings (access control, TLS) for a rig; see docs/security.md."""


def _role_options(fn):
    for role, kind in reversed(_ROLE_OPTIONS):
        what = "certificate common name" if kind == "cn" else "usrpwd username"
        fn = click.option(f"--{role}-{kind}", f"{role}_{kind}", multiple=True, metavar="NAME",
                          help=f"{what} of a {role} (repeatable)")(fn)
    return fn


@security_group.command("acl")
@click.option("--rig", default="sim", show_default=True, help="rig name: keys are powerbeam/<rig>/...")
@_role_options
@click.option("--ca", type=click.Path(exists=True, dir_okay=False), default=None, help="root CA certificate (PEM)")
@click.option("--cert", type=click.Path(exists=True, dir_okay=False), default=None, help="this node's certificate")
@click.option("--key", type=click.Path(exists=True, dir_okay=False), default=None, help="this node's private key")
@click.option("--no-mtls", is_flag=True, help="TLS without client certificates (then ACL cannot use common names)")
@click.option("--out", "-o", type=click.Path(dir_okay=False), default=None,
              help="write the config here (mode 0600) instead of printing it")
def acl_command(rig, ca, cert, key, no_mtls, out, **members):
    """A Zenoh config with the rig's access control (default deny), and TLS if --ca/--cert/--key are given."""
    cns = {role: members[f"{role}_cn"] for role in sec.ROLES if members[f"{role}_cn"]}
    users = {role: members[f"{role}_user"] for role in sec.ROLES if members[f"{role}_user"]}
    if cns and users:
        raise click.UsageError("use either certificate common names (--*-cn) or usernames (--*-user), not both")
    tls_files = (ca, cert, key)
    if any(tls_files) and not all(tls_files):
        raise click.UsageError("--ca, --cert and --key go together")
    try:
        settings = [sec.access_control(rig, cns or users, identity="username" if users else "certificate")]
        if all(tls_files):
            settings.append(sec.tls(ca, cert, key, mutual=not no_mtls))
    except ValueError as exc:  # SecurityConfigError, or an invalid rig name
        raise click.UsageError(str(exc)) from None
    if out:
        click.echo(f"wrote {sec.write_config(out, *settings)}", err=True)
    else:
        click.echo(json.dumps(sec.nested(sec.merge({"listen/endpoints": []}, *settings)), indent=2))
