"""Who may connect and what each identity may do: user/password authentication and access control.

Every session that listens (the router, a ``multicas operators --listen`` process, the in-process
sessions of ``multicas run``) admits only sessions that authenticate with a user and password of the
run's *credentials file* (Zenoh's ``transport/auth/usrpwd`` with the file as its ``dictionary_file``),
and applies an access-control list (Zenoh's ``access_control``, default deny) built per role:

=============  ==========================================================================================
user           may send (ingress at the listener)
=============  ==========================================================================================
``operators``  feedback queryables and replies, operator liveliness tokens, its status
``discovery``  subscribe to records, acknowledgements, feature updates, the step queryable, its token
``agents``     records of any robot, actions; queries to operators and discovery; acks, features, obs
``robot_N``    as ``agents`` but for robot ``robot_N`` only (its records, acks, observations, actions, token)
``world``      observations (``world/step/*``), its token; subscribe to actions and agents' liveliness;
               the agents' records forwarded to discovery, queries to operators and discovery
``router``     its status only
=============  ==========================================================================================

Everything else is denied, so a session with another role's credentials can neither publish records
(only agents), answer or pose as an operator (only ``operators``; liveliness tokens included), publish
feature updates (only discovery), publish observations (only the world), nor subscribe to the records
(only discovery). A session without valid credentials cannot connect at all; and a session configured
with credentials refuses to connect to a listener that does not authenticate (a squatter on the port).

The credentials file holds one ``user:password`` line per identity (Zenoh's dictionary format). It is
created 0600 (``multicas credentials`` or per run in the run folder) and refused when others may read
it. A connecting session uses the line of its role, or the only line of a file made for one identity.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from multicas.errors import ConfigError
from multicas.validation import validate_id

log = logging.getLogger(__name__)

#: The identities every run has (robots get ``robot_N`` identities on top).
ROLES: tuple[str, ...] = ("router", "operators", "discovery", "agents", "world")
#: The credentials file of a run folder.
CREDENTIALS_FILE = "credentials"
#: Zenoh's ACL message kinds.
ALL_MESSAGES: tuple[str, ...] = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
_LIVELINESS_READ = ("declare_liveliness_subscriber", "liveliness_query")
INSECURE_WARNING = (
    "INSECURE: authentication and access control are OFF (--insecure): any local process can connect, "
    "publish forged records, answer as an operator and read every record. Use only for debugging."
)


@dataclass(frozen=True, slots=True, kw_only=True)
class Auth:
    """How one session authenticates, and what it enforces when it listens.

    Attributes:
        user: the user this session authenticates as.
        password: its password.
        dictionary_file: the credentials file (every user a listener admits).
        access_control: the ACL (JSON text) a listening session enforces.
    """

    user: str
    password: str
    dictionary_file: str
    access_control: str

    def __repr__(self) -> str:
        return f"Auth(user={self.user!r}, dictionary_file={self.dictionary_file!r})"

    def settings(self, *, listening: bool) -> list[tuple[str, str]]:
        """The (config key, JSON5 value) pairs for a session; a listener also gets the dictionary and ACL."""
        usrpwd: dict[str, str] = {"user": self.user, "password": self.password}
        pairs = []
        if listening:
            usrpwd["dictionary_file"] = self.dictionary_file
            pairs.append(("access_control", self.access_control))
        return [("transport/auth/usrpwd", json.dumps(usrpwd)), *pairs]


@dataclass(frozen=True, slots=True)
class Credentials:
    """The users and passwords of one run, read from (or written to) ``path``."""

    path: Path
    users: Mapping[str, str]

    def __repr__(self) -> str:
        return f"Credentials({str(self.path)!r}, users={sorted(self.users)})"

    def auth(self, run: str, role: str) -> Auth:
        """The :class:`Auth` of a session of ``role`` in ``run``.

        Raises:
            ConfigError: the file has no line for ``role`` (and more than one line).
        """
        if role in self.users:
            user = role
        elif len(self.users) == 1:
            user = next(iter(self.users))
        else:
            raise ConfigError(f"{self.path}: no user {role!r} (users: {', '.join(sorted(self.users))})")
        acl = json.dumps(access_control(run, self.users))
        return Auth(user=user, password=self.users[user], dictionary_file=str(self.path), access_control=acl)


def identities(robots: int) -> list[str]:
    """The users of a run with ``robots`` robots: the roles, then ``robot_0`` .. ``robot_{robots-1}``."""
    return [*ROLES, *(f"robot_{i}" for i in range(robots))]


def write_private(path: Path, text: str, *, overwrite: bool = False) -> None:
    """Write ``text`` to a file created 0600 (never readable by others, whatever the umask).

    Raises:
        ConfigError: the file exists (unless ``overwrite``) or cannot be written.
    """
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise ConfigError(f"{path}: exists already (refusing to overwrite credentials)") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot create the file: {err.strerror}") from err
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        os.fchmod(fd, 0o600)
        fh.write(text)


def generate_credentials(path: str | Path, users: Iterable[str], *, overwrite: bool = False) -> Credentials:
    """Make a fresh random password for each of ``users`` and write them to ``path`` (0600).

    Raises:
        ConfigError: an invalid user name, or the file exists already (unless ``overwrite``).
    """
    names = [validate_id(u, "user") for u in users]
    if not names:
        raise ConfigError("credentials need at least one user")
    table = {name: secrets.token_hex(16) for name in dict.fromkeys(names)}
    target = Path(path)
    write_private(target, "".join(f"{u}:{p}\n" for u, p in table.items()), overwrite=overwrite)
    return Credentials(target, table)


def split_credentials(credentials: Credentials, folder: Path) -> dict[str, Path]:
    """Write one file per identity (0600, its line only) into ``folder`` (made 0700); returns user -> file.

    A process given its own file can authenticate as itself only: it holds no other identity's password.

    Raises:
        ConfigError: the folder exists already or a file cannot be written.
    """
    try:
        folder.mkdir(mode=0o700)
    except FileExistsError:
        raise ConfigError(f"{folder}: exists already (refusing to overwrite credentials)") from None
    except OSError as err:
        raise ConfigError(f"{folder}: cannot create the folder: {err.strerror}") from err
    files = {}
    for user, password in credentials.users.items():
        files[user] = folder / user
        write_private(files[user], f"{user}:{password}\n")
    return files


def load_credentials(path: str | Path) -> Credentials:
    """Read a credentials file (``user:password`` per line).

    Raises:
        ConfigError: missing, readable by group or others, or a malformed line (named by number).
    """
    target = Path(path)
    try:
        mode = target.stat().st_mode
        text = target.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{target}: no such credentials file (make one with `multicas credentials`)") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{target}: cannot read the credentials file: {err}") from err
    if not stat.S_ISREG(mode):
        raise ConfigError(f"{target}: the credentials file is not a regular file")
    if mode & 0o077:
        raise ConfigError(f"{target}: readable by others (mode {stat.S_IMODE(mode):o}); chmod 600 it")
    users: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        user, sep, password = line.partition(":")
        where = f"{target}:{number}"
        if not sep or not password or any(c.isspace() for c in line) or ":" in password:
            raise ConfigError(f"{where}: expected USER:PASSWORD (no spaces, one colon)")
        try:
            validate_id(user, "user")
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from None
        if user in users:
            raise ConfigError(f"{where}: user {user!r} appears twice")
        users[user] = password
    if not users:
        raise ConfigError(f"{target}: the credentials file has no user")
    return Credentials(target, users)


def _allow(rule_id: str, messages: Iterable[str], key_exprs: Iterable[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": ["ingress"],
        "permission": "allow",
        "key_exprs": list(key_exprs),
    }


def _role_rules(run: str, user: str) -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    """(messages, key expressions) that ``user`` may send, relative to ``multicas/{run}``."""
    status = (("declare_queryable", "reply"), (f"status/{user}/*",))
    query_status = (("query",), ("status/**",))
    if user == "operators":
        return [
            (("declare_queryable", "reply"), ("operators/*/feedback",)),
            (("liveliness_token",), ("operators/*/alive",)),
            status,
            query_status,
        ]
    if user == "discovery":
        return [
            (("declare_subscriber",), ("feedback/*",)),
            (("put",), ("acks/*",)),
            (
                ("put", "declare_queryable", "reply", "liveliness_token", *_LIVELINESS_READ),
                ("discovery/**", "discovery/features/@adv/**"),
            ),
            status,
            query_status,
        ]
    if user == "world":
        return [
            (("put",), ("world/step/*",)),
            (("liveliness_token",), ("world/alive",)),
            (("declare_subscriber",), ("world/action/*",)),
            (_LIVELINESS_READ, ("agents/*/alive",)),
            *_record_rules("*", world=True),
        ]
    if user == "router":
        return [status, query_status]
    robot = "*"
    if user != "agents":
        if not user.startswith("robot_"):
            return []
        robot = user
    return _record_rules(robot, world=False)


def _record_rules(robot: str, *, world: bool) -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    """What an agent (``robot`` = ``*`` or its own robot) may send; the world forwards records as agents do,
    but neither acts nor holds an agent's token."""
    own = () if world else (f"world/action/{robot}",)
    token = () if world else (f"agents/{robot}/alive",)
    watch = () if world else (f"world/step/{robot}",)
    return [
        (("put",), (f"feedback/{robot}", *own)),
        (("liveliness_token",), (*token, "discovery/features/@adv/sub/**")),
        (("declare_subscriber",), (f"acks/{robot}", *watch, "discovery/features")),
        (("query",), ("operators/*/feedback", "discovery/step", "discovery/features/@adv/**")),
        (_LIVELINESS_READ, ("operators/*/alive", "discovery/alive", "discovery/features/@adv/**", "world/alive")),
        (("query",), ("status/**",)),
    ]


def access_control(run: str, users: Iterable[str]) -> dict[str, Any]:
    """The ACL a listening session of ``run`` enforces for ``users`` (see the module docstring).

    Unknown users get no rule, i.e. nothing is allowed to them.
    """
    prefix = f"multicas/{validate_id(run, 'run')}"
    names = sorted(set(users))
    rules: list[dict[str, Any]] = [_allow("egress", ALL_MESSAGES, [f"{prefix}/**"])]
    rules[0]["flows"] = ["egress"]
    subjects, policies = [], []
    for user in names:
        ids = []
        for n, (messages, key_exprs) in enumerate(_role_rules(run, user)):
            rule_id = f"{user}-{n}"
            rules.append(_allow(rule_id, messages, (f"{prefix}/{k}" for k in key_exprs)))
            ids.append(rule_id)
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": f"{user}-policy", "rules": ["egress", *ids], "subjects": [user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def warn_insecure(what: str) -> None:
    """Log, loudly, that ``what`` runs without authentication and access control."""
    log.warning("%s: %s", what, INSECURE_WARNING)
