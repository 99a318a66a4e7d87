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
* `nodes/<user>/`: exactly what one node needs (its own credentials, `ca.pem`), to mount;
* `ca.pem`: the certificate authority every node checks the router's certificate against
  on a `tls/` link (compose), and `router.pem` / `router-key.pem`: the router's
  certificate (for the names `router`, `localhost` and 127.0.0.1) and its private key,
  signed by that authority (whose own key is not kept: nothing else is ever signed).

With mutual TLS (`coopcruise keys --mtls`) there are no passwords and no dictionary:
every node has `<user>.pem` / `<user>-key.pem`, a certificate of its own whose common name
is its Zenoh user, signed by the folder's authority; every link presents it and checks the
other end's against the authority, and the rules name their subjects by
`cert_common_names`. A node with a certificate of another authority cannot connect, as
one with a wrong password cannot.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from ..wire import topics

DICTIONARY = "credentials.txt"
NODES = "nodes"  # nodes/<user>/: what one node needs (write_keys)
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


def acl(names: list[str], by_certificate: bool = False) -> dict:
    """Zenoh's `access_control` section for these roles: for each role that owns key
    expressions, one rule denying put/delete on them, applied to every other role. A role
    is its Zenoh user name, or (`by_certificate`, mutual TLS) its certificate's common name."""
    rules, policies = [], []
    field = "cert_common_names" if by_certificate else "usernames"
    subjects = [{"id": user(n), field: [user(n)]} for n in names]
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
    subjects = {s["id"]: set(s.get("usernames") or s["cert_common_names"]) for s in rules["subjects"]}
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


def private(path: Path, text: str) -> None:
    """Write a file only its owner may read (0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def write_keys(folder: str | Path, names: list[str], tls: bool = True, hosts: tuple[str, ...] = (),
               mtls: bool = False) -> Path:
    """Fresh random passwords for every role, the dictionary and the rules, into `folder`
    (created private: 0700, files 0600); with `tls`, the router's certificate and its
    authority too (a bus on loopback, the local launcher's, has no router), valid also for
    `hosts` (names or addresses the nodes dial the router by, on several hosts). With
    `mtls`, no passwords: every node gets a certificate of its own (its common name its
    Zenoh user), signed by the folder's authority, and the rules name nodes by it."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)

    private(d / ACL, json.dumps(acl(names, by_certificate=mtls), indent=2) + "\n")
    if not mtls:
        creds = {user(n): secrets.token_urlsafe(18) for n in names}
        private(d / DICTIONARY, "".join(f"{u}:{p}\n" for u, p in creds.items()))
        for u, p in creds.items():
            private(d / f"{u}.json", json.dumps({"user": u, "password": p}) + "\n")
    if not (tls or mtls):  # the launcher's, for a bus on loopback: nothing to hand out
        return d
    ca, issued = certificates([n for n in names if n != ROUTER] if mtls else [], hosts=hosts)
    private(d / CA, ca)
    for u, (cert, key) in issued.items():
        private(d / f"{u}.pem", cert)  # the router's: router.pem, router-key.pem
        private(d / f"{u}-key.pem", key)
    _per_node(d, [n for n in names if n != ROUTER])
    return d


def _per_node(d: Path, names: list[str]) -> None:
    """`nodes/<user>/`: exactly what one node needs and no more (its password or its
    certificate and key, and the authority's certificate), for a container or a host to
    mount (compose mounts each node's folder as its /keys)."""
    for n in names:
        u = user(n)
        mine = d / NODES / u
        mine.mkdir(parents=True, exist_ok=True)
        os.chmod(d / NODES, 0o700)
        os.chmod(mine, 0o700)
        for f in (f"{u}.json", f"{u}.pem", f"{u}-key.pem", CA):
            if (d / f).exists():
                private(mine / f, (d / f).read_text())


def tls_material(days: int = 365, hosts: tuple[str, ...] = ()) -> tuple[str, str, str]:
    """A fresh certificate authority and a router certificate signed by it, as PEM: (the
    authority's certificate, the router's certificate, the router's key)."""
    ca, issued = certificates([], days, hosts)
    return ca, *issued[ROUTER]


def certificates(nodes: list[str], days: int = 365, hosts: tuple[str, ...] = ()) -> tuple[str, dict[str, tuple[str, str]]]:
    """A fresh certificate authority, and certificates signed by it (ECDSA P-256) for the
    router and for each of `nodes`, as PEM: (the authority's certificate, {user: (its
    certificate, its key)}). The router's is valid for TLS_NAMES, 127.0.0.1 and `hosts` (DNS
    names or IP addresses); a node's common name is its Zenoh user (what the rules'
    `cert_common_names` match), and it may both dial and listen (peers do both). The
    authority's own key is not kept: nothing else is ever signed."""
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

    def san(host: str):
        try:
            return x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            return x509.DNSName(host)

    def pem(c: x509.Certificate) -> str:
        return c.public_bytes(serialization.Encoding.PEM).decode()

    def key_pem(k) -> str:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption()).decode()

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = signed(name("coopcruise run authority"), ca_key.public_key(), name("coopcruise run authority"), ca_key,
                [(x509.BasicConstraints(ca=True, path_length=0), True),
                 (x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                key_encipherment=False, data_encipherment=False, key_agreement=False,
                                encipher_only=False, decipher_only=False), True)])
    both = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    issued = {}
    for n in [ROUTER, *nodes]:
        key = ec.generate_private_key(ec.SECP256R1())
        names = [*TLS_NAMES, "127.0.0.1", *hosts] if n == ROUTER else [user(n), "localhost", "127.0.0.1"]
        cert = signed(name(user(n)), key.public_key(), ca.subject, ca_key,
                      [(x509.SubjectAlternativeName([san(h) for h in dict.fromkeys(names)]), False),
                       (x509.BasicConstraints(ca=False, path_length=None), True), (both, False)])
        issued[user(n)] = (pem(cert), key_pem(key))
    return pem(ca), issued


class KeysError(ValueError):
    """A keys folder that does not hold what a node needs (one line)."""


def zenoh_auth(folder: str | Path, name: str) -> dict[str, str]:
    """The Zenoh config entries (path -> JSON) that make node `name` authenticate as
    itself, and, where the folder holds the rules (and the dictionary), check the others
    and apply them; on a `tls/` link, check the router's certificate (the router: present
    it). A folder of mutual TLS (`write_keys(mtls=True)`: the node's own certificate, no
    password) makes every link present the node's certificate and check the other end's."""
    d = Path(folder)
    own = d / f"{user(name)}.json"
    cert, key = d / f"{user(name)}.pem", d / f"{user(name)}-key.pem"
    if not own.exists() and name != ROUTER and cert.exists():
        return _mutual_tls(d, cert, key)
    if name == ROUTER and cert.exists() and not (d / DICTIONARY).exists():
        return _mutual_tls(d, cert, key)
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


def _mutual_tls(d: Path, cert: Path, key: Path) -> dict[str, str]:
    """A node's mutual-TLS entries: its certificate and key on every link it dials or
    listens on, the folder's authority to check the other end's, the rules where the
    folder has them (whoever holds acl.json applies them)."""
    for f in (key, d / CA):
        if not f.exists():
            raise KeysError(f"{f}: no such file (a node of mutual TLS needs its certificate, its key and the "
                            "authority's certificate: coopcruise keys --mtls)")
    path = lambda f: json.dumps(str(f.resolve()))  # noqa: E731
    out = {"transport/link/tls/root_ca_certificate": path(d / CA), "transport/link/tls/enable_mtls": "true"}
    for end in ("listen", "connect"):
        out[f"transport/link/tls/{end}_certificate"] = path(cert)
        out[f"transport/link/tls/{end}_private_key"] = path(key)
    if (d / ACL).exists():
        out["access_control"] = (d / ACL).read_text()
    return out
