"""The configuration's choice lists, each declared once as a :class:`enum.StrEnum`.

A member *is* its string (``Surface.PROPOSED == "proposed"``), so TOML values, Setup fields and
every user-visible name stay plain strings; the schema (:mod:`vacjax.setup.config`) and the
law's traced options (:mod:`vacjax.control.options`) take their choices from here. Order
matters: a traced option's code is the index of its member.
"""

from __future__ import annotations

import enum


class Mode(enum.StrEnum):
    LEADING = "leading"
    FOLLOWING = "following"


class Surface(enum.StrEnum):
    CONVENTIONAL = "conventional"  # eq. 9
    VELOCITY = "velocity"
    PROPOSED = "proposed"  # eq. 25


class Gain(enum.StrEnum):
    CONSTANT = "constant"
    REACHABILITY = "reachability"  # eq. 31


class Bound(enum.StrEnum):
    MEASURED = "measured"
    PAPER = "paper"
    CORRECTED = "corrected"


class Switching(enum.StrEnum):
    SIGN = "sign"
    SATURATION = "saturation"  # eq. 47
    VARIABLE = "variable"  # eq. 48


class Filter(enum.StrEnum):
    NONE = "none"
    LOWPASS = "lowpass"
    PSMF = "psmf"
    LOWPASS_PSMF = "lowpass_psmf"


class Kinematics(enum.StrEnum):
    AUTO = "auto"
    MJX = "mjx"
    CHAIN = "chain"


class Law(enum.StrEnum):
    SMC = "smc"
    ADMITTANCE_CT = "admittance-ct"
    SUPER_TWISTING = "super-twisting"


class InnerLoop(enum.StrEnum):
    COMPUTED_TORQUE = "computed-torque"
    IDEAL = "ideal"


class AdmittanceLaw(enum.StrEnum):
    VARIABLE = "variable"
    FIXED = "fixed"


class Accelerometer(enum.StrEnum):
    DELAYED = "delayed"
    EXACT = "exact"


class BoundCoupling(enum.StrEnum):
    AXIS = "axis"
    ROWS = "rows"


class AntiWindup(enum.StrEnum):
    NONE = "none"
    CONDITIONAL = "conditional"  # conditional integration
    BACK_CALCULATION = "back-calculation"  # Åström & Hägglund 2006, §3.5


def values(choice: type[enum.StrEnum]) -> tuple[str, ...]:
    """The plain strings of a choice, in declaration order (a schema's ``choices``)."""
    return tuple(member.value for member in choice)
