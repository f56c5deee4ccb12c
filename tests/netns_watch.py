"""A progress watcher for tests that cannot reach the run from where they are (another network namespace): it joins
the run's Zenoh network and prints each Progress message as one JSON line on stdout."""

from __future__ import annotations

import json
import queue
import sys

import msgspec

from cooplift import wire
from cooplift.wire import Keys, Progress
from cooplift.zconfig import ZenohOptions, open_session


def main(run: str, endpoint: str, secure: str | None = None) -> None:
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(ZenohOptions(run=run, connect=(endpoint,), secure=secure, identity="user")) as z:
        _sub = z.declare_subscriber(Keys(run).progress, lambda s: inbox.put(s.payload.to_bytes()))  # noqa: F841
        while True:
            msg, _ = wire.decode(Progress, inbox.get())
            if msg is not None:
                print(json.dumps(msgspec.to_builtins(msg)), flush=True)
                if msg.ended:
                    return


if __name__ == "__main__":
    main(*sys.argv[1:4])
