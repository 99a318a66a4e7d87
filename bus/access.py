"""Who may say what on the bus: per-node identities and the Zenoh access-control rules
generated from a run's roles (never written by hand).

Every node authenticates with Zenoh's user/password authentication as itself (the Zenoh
user of `agent/1` is `agent-1`). The rules deny `put` and `delete` on a key expression
that a node does not own (`topics.owned`) to every other role, for any run id; ownership
is the one of `topics.owner`, which the nodes also check on every message they decode.
The model is "allow by default, deny what belongs to someone else": Zenoh's priority
(explicit deny > explicit allow > default) makes the denials hold whatever else is
allowed, and a process that is no role at all cannot connect in the first place.

A keys folder (`coopcruise keys --out DIR`, or the launcher's per-run one) holds:

* `credentials.txt`: `user:password` per line, Zenoh's dictionary file: what a router
  (compose), or every peer (the local launcher), checks a connecting node against;
* `<user>.json`: one node's own user and password (all a client in compose needs);
* `acl.json`: the `access_control` section, for whoever holds the dictionary.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from . import topics

DICTIONARY = "credentials.txt"
ACL = "acl.json"
OBSERVER = "view"  # reads a run (coopcruise view): owns nothing, so may publish nothing a role owns
ROUTER = "router"


def user(name: str) -> str:
    """A node's Zenoh user name (no slashes)."""
    return name.replace("/", "-")


def roles(n_vehicles: int) -> list[str]:
    """Every identity of an n-vehicle run: its nodes, a live view, the router."""
    return [topics.COORDINATOR, topics.RECORDER, topics.PLANT, *(topics.agent(i) for i in range(n_vehicles)),
            OBSERVER, ROUTER]


def acl(names: list[str]) -> dict:
    """Zenoh's `access_control` section for these roles: for each role that owns key
    expressions, one rule denying put/delete on them, applied to every other role."""
    rules, policies = [], []
    subjects = [{"id": user(n), "usernames": [user(n)]} for n in names]
    for n in names:
        keys = topics.owned(n) if n not in (OBSERVER, ROUTER) else []
        if not keys:
            continue
        rules.append({"id": f"only-{user(n)}", "permission": "deny", "flows": ["ingress"],
                      "messages": ["put", "delete"], "key_exprs": keys})
        others = [user(o) for o in names if o != n]
        policies.append({"rules": [f"only-{user(n)}"], "subjects": others})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects, "policies": policies}


def allowed(rules: dict, name: str, key: str) -> bool:
    """Would these rules let `name` put on `key`? (An independent reading of the
    generated rules for tests and the README's table; key-expression matching of `*`
    and `**` only.)"""
    me = user(name)
    subjects = {s["id"]: set(s["usernames"]) for s in rules["subjects"]}
    by_id = {r["id"]: r for r in rules["rules"]}
    for policy in rules["policies"]:
        if any(me in subjects[s] for s in policy["subjects"]):
            for rid in policy["rules"]:
                r = by_id[rid]
                if r["permission"] == "deny" and "put" in r["messages"] and any(_matches(k, key) for k in r["key_exprs"]):
                    return False
    return rules["default_permission"] == "allow"


def _matches(expr: str, key: str) -> bool:
    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":  # zero or more chunks
            return any(match(e[1:], k[j:]) for j in range(len(k) + 1))
        return bool(k) and e[0] in ("*", k[0]) and match(e[1:], k[1:])

    return match(expr.split("/"), key.split("/"))


def write_keys(folder: str | Path, names: list[str]) -> Path:
    """Fresh random passwords for every role, the dictionary and the rules, into `folder`
    (created private: 0700, files 0600)."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    creds = {user(n): secrets.token_urlsafe(18) for n in names}

    def private(path: Path, text: str) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)

    private(d / DICTIONARY, "".join(f"{u}:{p}\n" for u, p in creds.items()))
    for u, p in creds.items():
        private(d / f"{u}.json", json.dumps({"user": u, "password": p}) + "\n")
    private(d / ACL, json.dumps(acl(names), indent=2) + "\n")
    return d


class KeysError(ValueError):
    """A keys folder that does not hold what a node needs (one line)."""


def zenoh_auth(folder: str | Path, name: str) -> dict[str, str]:
    """The Zenoh config entries (path -> JSON) that make node `name` authenticate as
    itself, and, where the folder holds the dictionary, check the others and apply the
    rules."""
    d = Path(folder)
    own = d / f"{user(name)}.json"
    try:
        creds = json.loads(own.read_text())
    except (OSError, ValueError) as exn:
        raise KeysError(f"{own}: {type(exn).__name__}: no credentials for {name} (make them with coopcruise keys)") from None
    usrpwd = {"user": creds["user"], "password": creds["password"]}
    out = {}
    if (d / DICTIONARY).exists():
        usrpwd["dictionary_file"] = str((d / DICTIONARY).resolve())
        if (d / ACL).exists():
            out["access_control"] = (d / ACL).read_text()
    out["transport/auth/usrpwd"] = json.dumps(usrpwd)
    return out
