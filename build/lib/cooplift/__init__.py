"""cooplift: cooperative aerial lifting with decentralised disturbance-rejecting MPC."""

__version__ = "0.1.0"
