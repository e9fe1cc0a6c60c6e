"""Default tensordict keys shared by q, π, η, the hierarchical policy and the losses.

Every module and loss takes its keys as arguments (losses also through ``set_keys``); these
are only the defaults. Data keys come from :mod:`tvirl.data.contract`.
"""

from tvirl.data.contract import ACTION, COMMAND_EVENT, CONTEXT, MASK, OBSERVATION, TASK

OPTION_B = ("option", "b")  # b_t: an option starts at t (bool)
OPTION_Z = ("option", "z")  # z_t: the current option (held within an option)
PREV_ACTION = "prev_action"  # a_{t-1} (0 at t = 0)
PREV_B = ("option", "prev_b")  # b_{t-1} (False at t = 0)
PREV_Z = ("option", "prev_z")  # z_{t-1} (0 at t = 0)
OPTION_STEPS = ("option", "steps")  # steps the current option has lasted before t (0 at t = 0)
PI_STATE = (("recurrent_state", "pi_h"), ("recurrent_state", "pi_c"))
ETA_STATE = (("recurrent_state", "eta_h"), ("recurrent_state", "eta_c"))

__all__ = [
    "ACTION",
    "COMMAND_EVENT",
    "CONTEXT",
    "MASK",
    "OBSERVATION",
    "TASK",
    "OPTION_B",
    "OPTION_Z",
    "PREV_ACTION",
    "PREV_B",
    "PREV_Z",
    "OPTION_STEPS",
    "PI_STATE",
    "ETA_STATE",
]
