"""``install-service``: the packaged systemd unit (``companion/scenefix-companion.service``,
``ground/scenefix-ground.service``) written with this machine's values: the user it runs as, its
working directory (where it writes what it writes; relative paths in the config are taken from
the config file's folder), and ``ExecStart`` naming the
program of the virtual environment that runs this command, with the config as an absolute path.
It writes one file and says what is missing (user, folder, config) and what to run next; it
creates no user and starts nothing."""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path


def render_unit(template: str, user: str, workdir: str, exec_start: str) -> str:
    """``template`` with its ``User=``, ``WorkingDirectory=`` and ``ExecStart=`` lines replaced."""
    values = {"User": user, "WorkingDirectory": workdir, "ExecStart": exec_start}
    out = []
    for line in template.splitlines():
        key = line.split("=", 1)[0]
        out.append(f"{key}={values.pop(key)}" if key in values and "=" in line else line)
    if values:
        raise ValueError(f"the unit template has no {', '.join(values)} line")
    return "\n".join(out) + "\n"


def _missing_user(user: str) -> bool:
    try:
        import pwd
    except ImportError:  # pragma: no cover - not a POSIX system
        return False
    try:
        pwd.getpwnam(user)
    except KeyError:
        return True
    return False


def _cmd(args: argparse.Namespace) -> int:
    program, package = args.service_program, args.service_package
    template = (resources.files(package) / f"{program}.service").read_text(encoding="utf-8")
    exe = Path(sys.executable).parent.absolute() / program
    config = Path(args.config).absolute()
    unit = render_unit(template, args.user, args.workdir, f"{exe} --config {config}")
    if args.print:
        sys.stdout.write(unit)
        return 0
    dest = Path(args.dest) / f"{program}.service"
    dest.write_text(unit, encoding="utf-8")
    print(f"wrote {dest} (User={args.user}, WorkingDirectory={args.workdir}, ExecStart={exe} --config {config})")
    notes = []
    if _missing_user(args.user):
        notes.append(f"no user {args.user!r} yet: sudo useradd --system --create-home --home-dir {args.workdir} "
                     f"--groups dialout {args.user}")
    elif not Path(args.workdir).is_dir():
        notes.append(f"no folder {args.workdir} yet: sudo install -d -o {args.user} {args.workdir}")
    if not exe.is_file():
        notes.append(f"{exe} does not exist: run install-service with the venv's own {program}")
    if not config.is_file():
        notes.append(f"no config {config} yet: copy the example and edit it, then {program} --config {config} "
                     "--check-config")
    for note in notes:
        print(f"note: {note}")
    print(f"next: sudo systemctl daemon-reload && sudo systemctl enable --now {program}; "
          f"logs: journalctl -u {program} -f")
    return 0


def add_install_service_command(sub, program: str, package: str, example_config: str) -> None:
    """Register ``install-service`` for ``program`` (its unit template lies in ``package``)."""
    p = sub.add_parser("install-service", help="write the systemd unit for this machine (user, folders, this venv)",
                       description=f"Write {program}.service with this machine's values: User, WorkingDirectory "
                                   f"and ExecStart with this virtual environment's {program} and the config as "
                                   "an absolute path. Creates no user and starts nothing: it says what to do next.")
    p.add_argument("--config", required=True, metavar="TOML",
                   help=f"the configuration the service runs with (e.g. /etc/scenefix/{example_config})")
    p.add_argument("--user", default="scenefix", help="the user it runs as (default scenefix)")
    p.add_argument("--workdir", default="/var/lib/scenefix",
                   help="its working directory (default /var/lib/scenefix; relative paths in the config are "
                        "taken from the config file's folder, not from here)")
    p.add_argument("--dest", default="/etc/systemd/system", metavar="DIR",
                   help="where the unit goes (default /etc/systemd/system)")
    p.add_argument("--print", action="store_true", help="print the unit instead of writing it")
    p.set_defaults(func=_cmd, service_program=program, service_package=package)
