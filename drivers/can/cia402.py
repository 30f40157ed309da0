"""The CiA 402 drive state machine, both ends of it, as tables.

- the master's walk (:data:`TOWARDS_OPERATION_ENABLED`): from each state, the state the drive
  goes to next on the way to OPERATION ENABLED and the controlwords that take it there. It is
  canopen's ``State402`` path (its ``TRANSITIONTABLE`` and ``next_state_indirect``) written out,
  with the fault reset as the rising edge of bit 7 it needs (a test checks the two agree);
- the statusword decoding (:func:`state_from_statusword`, canopen's masks);
- the device's side, for the emulated drives: the statusword bits of each state
  (:data:`STATE_BITS`), the commands a controlword gives (:func:`command_from_controlword`)
  and the transitions they make (:data:`DEVICE_TRANSITIONS`);
- the interpolation period 0x60C2 of cyclic synchronous position mode.
"""

from __future__ import annotations

from canopen.profiles.p402 import State402

OPERATION_ENABLED = "OPERATION ENABLED"
FAULT_STATES = ("FAULT", "FAULT REACTION ACTIVE")
MODE_CYCLIC_SYNCHRONOUS_POSITION = 8          # 0x6060

CW_DISABLE_VOLTAGE = State402.CW_DISABLE_VOLTAGE      # 0x00
CW_SHUTDOWN = State402.CW_SHUTDOWN                    # 0x06
CW_SWITCH_ON = State402.CW_SWITCH_ON                  # 0x07
CW_ENABLE_OPERATION = State402.CW_OPERATION_ENABLED   # 0x0F
CW_FAULT_RESET = State402.CW_SWITCH_ON_DISABLED       # 0x80: bit 7, the fault reset

#: Statusword bits 0-3, 5, 6 (mask 0x6F) of OPERATION ENABLED.
STATUS_MASK, STATUS_OPERATION_ENABLED = 0x6F, 0x27

# ---------------------------------------------------------------------------------- master
#: state -> (next state towards OPERATION ENABLED, controlwords to write, in order). NOT READY
#: TO SWITCH ON and FAULT REACTION ACTIVE move on by themselves; FAULT needs bit 7 low first.
TOWARDS_OPERATION_ENABLED: dict[str, tuple[str, tuple[int, ...]]] = {
    "NOT READY TO SWITCH ON": ("SWITCH ON DISABLED", (CW_DISABLE_VOLTAGE,)),
    "SWITCH ON DISABLED": ("READY TO SWITCH ON", (CW_SHUTDOWN,)),
    "READY TO SWITCH ON": ("SWITCHED ON", (CW_SWITCH_ON,)),
    "SWITCHED ON": (OPERATION_ENABLED, (CW_ENABLE_OPERATION,)),
    "QUICK STOP ACTIVE": (OPERATION_ENABLED, (CW_ENABLE_OPERATION,)),
    "FAULT": ("SWITCH ON DISABLED", (CW_DISABLE_VOLTAGE, CW_FAULT_RESET)),
    "FAULT REACTION ACTIVE": ("FAULT", (CW_DISABLE_VOLTAGE,)),
}


def state_from_statusword(statusword: int) -> str:
    """CiA 402 state name of a statusword (canopen's masks); 'UNKNOWN' if none matches."""
    for state, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return state
    return "UNKNOWN"


def interpolation_period(period: float) -> tuple[int, int]:
    """0x60C2 value and index (10^index s) representing ``period`` s, as exactly as a U8 allows;
    ``ValueError`` if none does."""
    for index in (-3, -4, -5, -2):
        value = period / 10.0**index
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return int(round(value)), index
    for index in (-3, -4, -5):
        value = round(period / 10.0**index)
        if 1 <= value <= 255:
            return int(value), index
    raise ValueError(f"SYNC period {period} s cannot be written to 0x60C2")


# ---------------------------------------------------------------------------------- device
#: Statusword bits of each state (bit 4 voltage enabled, bit 9 remote are added where they apply).
STATE_BITS = {
    "NOT READY TO SWITCH ON": 0x0000, "SWITCH ON DISABLED": 0x0040, "READY TO SWITCH ON": 0x0021,
    "SWITCHED ON": 0x0023, "OPERATION ENABLED": 0x0027, "QUICK STOP ACTIVE": 0x0007,
    "FAULT REACTION ACTIVE": 0x000F, "FAULT": 0x0008,
}

#: (state, command) -> next state, CiA 402 figure "state machine", transitions 2-16. Quick stop
#: (option code 2 in 0x605A): the drive stops and goes on to SWITCH ON DISABLED at once, so it is
#: never seen in QUICK STOP ACTIVE; the rows from there are for completeness.
DEVICE_TRANSITIONS = {
    ("SWITCH ON DISABLED", "shutdown"): "READY TO SWITCH ON",            # 2
    ("READY TO SWITCH ON", "switch on"): "SWITCHED ON",                  # 3
    ("READY TO SWITCH ON", "enable operation"): "OPERATION ENABLED",     # 3 + 4
    ("SWITCHED ON", "enable operation"): "OPERATION ENABLED",            # 4
    ("OPERATION ENABLED", "switch on"): "SWITCHED ON",                   # 5 (disable operation)
    ("SWITCHED ON", "shutdown"): "READY TO SWITCH ON",                   # 6
    ("READY TO SWITCH ON", "disable voltage"): "SWITCH ON DISABLED",     # 7
    ("READY TO SWITCH ON", "quick stop"): "SWITCH ON DISABLED",          # 7
    ("OPERATION ENABLED", "shutdown"): "READY TO SWITCH ON",             # 8
    ("OPERATION ENABLED", "disable voltage"): "SWITCH ON DISABLED",      # 9
    ("SWITCHED ON", "disable voltage"): "SWITCH ON DISABLED",            # 10
    ("SWITCHED ON", "quick stop"): "SWITCH ON DISABLED",                 # 10
    ("OPERATION ENABLED", "quick stop"): "SWITCH ON DISABLED",           # 11 + 12 (option code 2)
    ("QUICK STOP ACTIVE", "disable voltage"): "SWITCH ON DISABLED",      # 12
    ("FAULT", "fault reset"): "SWITCH ON DISABLED",                      # 15
    ("QUICK STOP ACTIVE", "enable operation"): "OPERATION ENABLED",      # 16
}


def command_from_controlword(controlword: int, previous: int) -> str | None:
    """The CiA 402 device command a controlword gives (bits 7, 3..0); a fault reset is the
    rising edge of bit 7."""
    if controlword & 0x80:
        return "fault reset" if not previous & 0x80 else None
    if not controlword & 0x02:
        return "disable voltage"
    if not controlword & 0x04:
        return "quick stop"
    if controlword & 0x07 == 0x06:
        return "shutdown"
    if controlword & 0x0F == 0x07:
        return "switch on"
    if controlword & 0x0F == 0x0F:
        return "enable operation"
    return None
