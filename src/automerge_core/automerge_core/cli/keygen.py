"""`automerge keygen`: a keys file for per-agent descriptor authentication (HMAC-SHA256)."""

from __future__ import annotations

import argparse
from pathlib import Path

from automerge_core.link.auth import write_keys
from automerge_core.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = (
        "The server reads the whole file (config/secure/server.yaml, auth.keys_file); give each robot "
        "only its own entry (config/secure/agent.yaml, auth.keys_file). Written with mode 0600."
    )
    parser.add_argument("agents", nargs="+", help="agent ids (the robots' namespaces)")
    parser.add_argument("--out", type=Path, required=True, help="keys file to write (YAML)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file")


def run(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.force:
        raise ConfigError(f"{args.out} exists (--force replaces its keys)")
    keys = write_keys(args.out, args.agents)
    print(f"wrote {len(keys)} keys to {args.out}: {', '.join(sorted(keys))}")
    return 0
