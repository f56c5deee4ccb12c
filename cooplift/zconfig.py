"""Zenoh session configuration for every role (kernel: the zenoh package is imported only when a session opens).

Topology: the simhost is a Zenoh router listening on explicit endpoints (tcp/127.0.0.1:7447 unless told otherwise);
every other role is a client connected to it, so every message has a route (planner -> router -> agent) without
gossip, and a role on another machine needs nothing but the simhost's endpoint. Multicast scouting is off unless
asked (Zenoh's default scouts and listens on every interface). `--zenoh-config FILE` (Zenoh's own JSON5) is the base
for anything else; the explicit flags are applied on top of it.
"""

from __future__ import annotations

import json
import queue
import time
from dataclasses import dataclass

from cooplift import logs, wire
from cooplift.scenario import Scenario
from cooplift.wire import MAX_PAYLOAD_BYTES, Keys

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # CONTRACT.md: a run's simhost listens here unless told otherwise
DEFAULT_RUN = "default"
# Zenoh drops a message larger than this as it reassembles it: twice the wire's own bound, so that every message
# cooplift sends gets through. Its shared memory is off: with it (the default) a payload over 3 kB from a process on
# the same host came through a shared pool, past this bound, and ten 10 MB ones left the simhost +31-48 MB for good
# (our messages are small; a 64-drone snapshot is ~10 kB)
MAX_MESSAGE_BYTES = 2 * MAX_PAYLOAD_BYTES
LEASE_MS = 1000  # a frozen peer is declared gone after this (Zenoh's default, 10 s, is too slow for a failsafe)
CONNECT_TIMEOUT_MS = 10000  # a client waits this long for the router to come up


class ZenohSetupError(RuntimeError):
    """A session that cannot be opened with these settings; str() is the one-line reason."""


@dataclass(frozen=True)
class ZenohOptions:
    run: str = DEFAULT_RUN  # key prefix cooplift/<run>/ ("*" for a role that finds the run it joins)
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast: bool = False
    config_file: str | None = None
    secure: str | None = None  # a folder from `cooplift certs`: TLS with mutual authentication and access rules
    identity: str = "user"  # whose certificate this session shows (see cooplift/security.py)
    shared_memory: bool = False  # Zenoh's shared memory (off: see MAX_MESSAGE_BYTES and docs/runtime.md's floors)


def config_dict(opts: ZenohOptions, router: bool) -> dict:
    """The settings cooplift imposes for a router (the simhost) or a client (every other role)."""
    conf: dict = {
        "mode": "router" if router else "client",
        "scouting": {"multicast": {"enabled": opts.multicast}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": LEASE_MS, "keep_alive": 4},
                               "rx": {"max_message_size": MAX_MESSAGE_BYTES}},
                      "shared_memory": {"enabled": opts.shared_memory}},
    }
    ends = (lambda e: [_tls(x) for x in e]) if opts.secure else list
    if router:
        conf["listen"] = {"endpoints": ends(opts.listen or (DEFAULT_ENDPOINT,))}
        if opts.connect:
            conf["connect"] = {"endpoints": ends(opts.connect)}
    else:
        conf["connect"] = {"endpoints": ends(opts.connect or (DEFAULT_ENDPOINT,)),
                           "timeout_ms": CONNECT_TIMEOUT_MS, "exit_on_failure": True,
                           "retry": {"period_init_ms": 50, "period_max_ms": 500}}
        if opts.listen:
            conf["listen"] = {"endpoints": ends(opts.listen)}
    if opts.secure:
        _secure(conf, opts, router)
    return conf


def _tls(endpoint: str) -> str:
    """--secure: a tcp/ endpoint is reached over TLS on the same address."""
    return "tls/" + endpoint[4:] if endpoint.startswith("tcp/") else endpoint


def _secure(conf: dict, opts: ZenohOptions, router: bool) -> None:
    """Mutual TLS with the folder's CA, this session's certificate, and on the router the access rules."""
    from cooplift.security import access_control, material

    m = material(opts.secure, "sim" if router else opts.identity)
    side = "listen" if router else "connect"
    conf["transport"]["link"]["tls"] = {"root_ca_certificate": m["ca"], "enable_mtls": True,
                                        "verify_name_on_connect": True, f"{side}_certificate": m["cert"],
                                        f"{side}_private_key": m["key"]}
    if router:
        conf["access_control"] = access_control(opts.run, opts.secure)


def open_session(opts: ZenohOptions, router: bool = False):
    """An open zenoh.Session (use it as a context manager: a session left open hangs the interpreter at exit)."""
    import zenoh

    try:
        conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
        for path, value in _flatten(config_dict(opts, router)).items():
            conf.insert_json5(path, json.dumps(value))
    except Exception as exc:  # zenoh raises ZError (and others) with its own text
        raise ZenohSetupError(f"zenoh config: {_first_line(exc)}") from None
    try:
        return zenoh.open(conf)
    except Exception as exc:
        where = ", ".join(opts.listen or (DEFAULT_ENDPOINT,)) if router else ", ".join(opts.connect or
                                                                                       (DEFAULT_ENDPOINT,))
        verb = "cannot listen on" if router else "cannot reach the simhost at"
        raise ZenohSetupError(f"{verb} {where}: {_first_line(exc)}") from None


def _flatten(d: dict, prefix: str = "") -> dict:
    """Nested settings -> {"a/b/c": leaf} (lists, and sections Zenoh leaves null by default, are leaves)."""
    out = {}
    for k, v in d.items():
        path = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict) and k not in ("retry", "access_control"):
            out.update(_flatten(v, path))
        else:
            out[path] = v
    return out


def _first_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__).split(" at /")[0]


def find_sim(session, run: str, timeout_s: float) -> str:
    """Wait for a simhost's liveliness token (run may be '*': any run) and return its run id. Raises
    ZenohSetupError if none appears within timeout_s, or if run is '*' and several runs answer."""
    seen: queue.SimpleQueue = queue.SimpleQueue()
    sub = session.liveliness().declare_subscriber(Keys(run).alive_sim, lambda s: seen.put(str(s.key_expr)),
                                                  history=True)
    try:
        key = seen.get(timeout=timeout_s)
    except queue.Empty:
        raise ZenohSetupError(f"no simhost of run {run!r} answered within {timeout_s:g} s") from None
    finally:
        sub.undeclare()
    runs = {Keys.run_of(key)}
    if run == "*":
        runs |= {Keys.run_of(str(r.ok.key_expr)) for r in session.liveliness().get(Keys("*").alive_sim, timeout=1.0)
                 if r.ok}
        if len(runs) > 1:
            raise ZenohSetupError(f"several runs are on this network ({', '.join(sorted(runs))}): pick one with --run")
    found = runs.pop()
    logs.set_run(found)  # from here on, every log line names it
    return found


def fetch_scenario(session, keys: Keys, timeout_s: float = 10.0):
    """The scenario the simhost is flying (its sim/scenario queryable), decoded and validated by wire.decode;
    ZenohSetupError naming what is wrong if it does not come or does not decode."""
    for reply in session.get(keys.scenario, timeout=timeout_s):
        if reply.ok is not None:
            scenario, reason = wire.decode(Scenario, reply.ok.payload.to_bytes())
            if scenario is None:
                raise ZenohSetupError(f"the simhost's scenario does not decode: {reason}")
            return scenario
    raise ZenohSetupError(f"the simhost did not send its scenario within {timeout_s:g} s")


def watch_sim(session, run: str, on_gone) -> object:
    """Call on_gone() when the simhost's liveliness token disappears; keep the returned subscriber."""
    import zenoh

    def seen(sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            on_gone()

    return session.liveliness().declare_subscriber(Keys(run).alive_sim, seen)


def ask(session, key: str, request, reply_type, timeout_s: float, who: str):
    """Send a request (a wire message) to a queryable and return its decoded reply; ZenohSetupError if nobody
    answers within timeout_s or the answer does not decode."""
    start = time.monotonic()
    for reply in session.get(key, payload=wire.encode(request), timeout=timeout_s):
        if reply.ok is None:
            continue
        msg, reason = wire.decode(reply_type, reply.ok.payload.to_bytes())
        if msg is None:
            raise ZenohSetupError(f"the {who}'s reply does not decode: {reason}")
        return msg
    if time.monotonic() - start < 0.5 * timeout_s:  # Zenoh ends a query at once when nothing can answer it
        raise ZenohSetupError(f"no {who} is running in this mission (nothing answers on {key})")
    raise ZenohSetupError(f"no {who} answered within {timeout_s:g} s (is a mission running?)")
