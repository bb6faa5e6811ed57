"""``odoviz users``: add, list, remove, passwd, token (docs/auth.md).

They work on the state folder's user store (``state_dir/users.sqlite3``) directly, so whoever can
write the server's state folder manages its accounts; a running server sees changes at once (a
removed user's sessions and tokens stop working on their next request).
"""

from __future__ import annotations

import argparse
import getpass
import sys
from datetime import UTC, datetime
from typing import Any

import orjson

from odoviz_server.auth import ROLES, UserStore, users_path
from odoviz_server.cli.common import settings_from_args
from odoviz_server.errors import ConfError


def add_users_commands(sub: Any, common: argparse.ArgumentParser) -> None:
    """The ``users`` command and its subcommands."""
    users = sub.add_parser("users", parents=[common], help="accounts: add, list, remove, passwd, token")
    users.set_defaults(command=lambda args: users.print_help())
    usub = users.add_subparsers(title="user commands")
    secret = argparse.ArgumentParser(add_help=False)
    secret.add_argument("--password-stdin", action="store_true",
                        help="read the password from the first line of stdin (scripts) instead of asking twice")

    add = usub.add_parser("add", parents=[common, secret], help="add an account")
    add.add_argument("name")
    add.add_argument("--role", choices=ROLES, default="user", help="admin: may cancel and delete anyone's jobs")
    add.set_defaults(command=cmd_add)
    listing = usub.add_parser("list", parents=[common], help="list the accounts")
    listing.add_argument("--json", action="store_true", help="print JSON")
    listing.set_defaults(command=cmd_list)
    remove = usub.add_parser("remove", parents=[common], help="delete an account with its tokens and sessions")
    remove.add_argument("name")
    remove.set_defaults(command=cmd_remove)
    passwd = usub.add_parser("passwd", parents=[common, secret], help="set a new password (ends its sessions)")
    passwd.add_argument("name")
    passwd.set_defaults(command=cmd_passwd)
    token = usub.add_parser("token", parents=[common], help="make an API token (printed once), list or revoke them")
    token.add_argument("name")
    token.add_argument("--label", default="", help="what the token is for, e.g. 'laptop cli'")
    token.add_argument("--list", action="store_true", help="list the user's tokens instead (ids, never the tokens)")
    token.add_argument("--revoke", metavar="ID", default=None, help="revoke the token with this id")
    token.set_defaults(command=cmd_token)


def open_users(args: argparse.Namespace) -> UserStore:
    """The user store of the command's state folder (created on first use)."""
    return UserStore(users_path(settings_from_args(args).state_dir))


def read_password(args: argparse.Namespace) -> str:
    """From stdin's first line (``--password-stdin``), else asked twice on the terminal."""
    if args.password_stdin:
        return sys.stdin.readline().rstrip("\r\n")
    if not sys.stdin.isatty():
        raise ConfError("no terminal to ask for the password: pipe it in with --password-stdin")
    first = getpass.getpass("password: ")
    if getpass.getpass("again: ") != first:
        raise ConfError("the two passwords differ")
    return first


def cmd_add(args: argparse.Namespace) -> int:
    store = open_users(args)
    try:
        user = store.add(args.name, read_password(args), args.role)
    finally:
        store.close()
    print(f"user {user.name} added ({user.role})", file=sys.stderr)
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    store = open_users(args)
    try:
        users = store.list()
    finally:
        store.close()
    if args.json:
        sys.stdout.write(orjson.dumps([u.to_dict() for u in users], option=orjson.OPT_INDENT_2).decode() + "\n")
        return 0
    for u in users:
        print(f"{u.name:<24} {u.role:<6} created {_when(u.created_at)}")
    return 0


def cmd_remove(args: argparse.Namespace) -> int:
    store = open_users(args)
    try:
        store.remove(args.name)
    finally:
        store.close()
    print(f"user {args.name} removed", file=sys.stderr)
    return 0


def cmd_passwd(args: argparse.Namespace) -> int:
    store = open_users(args)
    try:
        store.set_password(args.name, read_password(args))
    finally:
        store.close()
    print(f"password of {args.name} changed; its sessions ended", file=sys.stderr)
    return 0


def cmd_token(args: argparse.Namespace) -> int:
    store = open_users(args)
    try:
        if args.revoke is not None:
            store.revoke_token(args.name, args.revoke)
            print(f"token {args.revoke} of {args.name} revoked", file=sys.stderr)
        elif args.list:
            for t in store.tokens(args.name):
                used = _when(t["last_used_at"]) if t["last_used_at"] else "never"
                print(f"{t['id']}  created {_when(t['created_at'])}  last used {used}  {t['label']}")
        else:
            token_id, token = store.create_token(args.name, args.label)
            print(f"token {token_id} for {args.name} (shown once; send it as 'Authorization: Bearer ...', "
                  "or set ODOVIZ_TOKEN for `odoviz jobs --server`):", file=sys.stderr)
            print(token)
    finally:
        store.close()
    return 0


def _when(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%d %H:%M UTC")
