"""The bridge's option values, as types (the command line takes its choices from them; no pymavlink import)."""

from typing import Literal

Autopilot = Literal["px4", "ardupilot"]
OnStale = Literal["none", "hold", "land"]  # what the bridge commands when its agent's commands stop
Stamp = Literal["vehicle", "ref"]  # a state's tick: from the vehicle's time, or from the drone's references
