"""Per-wheel signal names of the CAN contract (dbc/vehicle.dbc), in the FL, FR, RL, RR order of every
per-wheel tuple in the plant and the controller."""

WHEELS = ("FL", "FR", "RL", "RR")
WHEEL_SPEED = tuple(f"WhlSpd_{w}" for w in WHEELS)    # WHEEL_SPEEDS, rad/s
STEER_ACTUAL = tuple(f"StrAct_{w}" for w in WHEELS)   # STEER_FB, deg
TORQUE_ACTUAL = tuple(f"TrqAct_{w}" for w in WHEELS)  # TORQUE_FB, N*m
STEER_CMD = tuple(f"StrCmd_{w}" for w in WHEELS)      # STEER_CMD, deg
TORQUE_CMD = tuple(f"TrqCmd_{w}" for w in WHEELS)     # TORQUE_CMD, N*m
