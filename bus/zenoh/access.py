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
* `acl.json`: the `access_control` section, for whoever holds the dictionary;
* `ca.pem`: the certificate authority every node checks the router's certificate against
  on a `tls/` link (compose), and `router.pem` / `router-key.pem`: the router's
  certificate (for the names `router`, `localhost` and 127.0.0.1) and its private key,
  signed by that authority (whose own key is not kept: nothing else is ever signed).
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from ..wire import topics

DICTIONARY = "credentials.txt"
ACL = "acl.json"
CA, ROUTER_CERT, ROUTER_KEY = "ca.pem", "router.pem", "router-key.pem"
TLS_NAMES = ("router", "localhost")  # the router's certificate is valid for these (and 127.0.0.1)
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
    generated rules for tests and the documentation's table; key-expression matching of `*`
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


def write_keys(folder: str | Path, names: list[str], tls: bool = True, hosts: tuple[str, ...] = ()) -> Path:
    """Fresh random passwords for every role, the dictionary and the rules, into `folder`
    (created private: 0700, files 0600); with `tls`, the router's certificate and its
    authority too (a bus on loopback, the local launcher's, has no router), valid also for
    `hosts` (names or addresses the nodes dial the router by, on several hosts)."""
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
    if not tls:
        return d
    ca, cert, key = tls_material(hosts=hosts)
    private(d / CA, ca)
    private(d / ROUTER_CERT, cert)
    private(d / ROUTER_KEY, key)
    return d


def tls_material(days: int = 365, hosts: tuple[str, ...] = ()) -> tuple[str, str, str]:
    """A fresh certificate authority and a router certificate signed by it (ECDSA P-256),
    as PEM: (the authority's certificate, the router's certificate, the router's key). The
    certificate is valid for TLS_NAMES, 127.0.0.1 and `hosts` (DNS names or IP addresses)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def signed(subject, public_key, issuer, issuer_key, extensions) -> x509.Certificate:
        b = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(public_key)
             .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
             .not_valid_after(now + datetime.timedelta(days=days)))
        for ext, critical in extensions:
            b = b.add_extension(ext, critical=critical)
        return b.sign(issuer_key, hashes.SHA256())

    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca = signed(name("coopcruise run authority"), ca_key.public_key(), name("coopcruise run authority"), ca_key,
                [(x509.BasicConstraints(ca=True, path_length=0), True),
                 (x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                key_encipherment=False, data_encipherment=False, key_agreement=False,
                                encipher_only=False, decipher_only=False), True)])
    def san(host: str):
        try:
            return x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            return x509.DNSName(host)

    sans = [san(h) for h in dict.fromkeys([*TLS_NAMES, "127.0.0.1", *hosts])]
    cert = signed(name("router"), key.public_key(), ca.subject, ca_key,
                  [(x509.SubjectAlternativeName(sans), False), (x509.BasicConstraints(ca=False, path_length=None), True),
                   (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), False)])

    def pem(c: x509.Certificate) -> str:
        return c.public_bytes(serialization.Encoding.PEM).decode()

    return pem(ca), pem(cert), key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                 serialization.NoEncryption()).decode()


class KeysError(ValueError):
    """A keys folder that does not hold what a node needs (one line)."""


def zenoh_auth(folder: str | Path, name: str) -> dict[str, str]:
    """The Zenoh config entries (path -> JSON) that make node `name` authenticate as
    itself, and, where the folder holds the dictionary, check the others and apply the
    rules; on a `tls/` link, check the router's certificate (the router: present it)."""
    d = Path(folder)
    own = d / f"{user(name)}.json"
    try:
        creds = json.loads(own.read_text())
    except (OSError, ValueError) as exn:
        raise KeysError(f"{own}: {type(exn).__name__}: no credentials for {name} (make them with coopcruise keys)") from None
    usrpwd = {"user": creds["user"], "password": creds["password"]}
    out = {}
    if (d / CA).exists():  # a tls/ link checks the router's certificate against the run's authority
        out["transport/link/tls/root_ca_certificate"] = json.dumps(str((d / CA).resolve()))
    if name == ROUTER and (d / ROUTER_CERT).exists() and (d / ROUTER_KEY).exists():
        out["transport/link/tls/listen_certificate"] = json.dumps(str((d / ROUTER_CERT).resolve()))
        out["transport/link/tls/listen_private_key"] = json.dumps(str((d / ROUTER_KEY).resolve()))
    if (d / DICTIONARY).exists():
        usrpwd["dictionary_file"] = str((d / DICTIONARY).resolve())
        if (d / ACL).exists():
            out["access_control"] = (d / ACL).read_text()
    out["transport/auth/usrpwd"] = json.dumps(usrpwd)
    return out
