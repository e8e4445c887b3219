"""Units of drive-log columns: recognised in header names (`Velocity [km/h]`, `vx(m/s)`, `AccX Gs`) or stated
in `--columns` (`vel=Speed:kmh`), and converted to the SI units of the data contract.

Only the physical columns carry a unit the model depends on: speed (`vel`), acceleration (`acc`), time and
altitude. Command columns (`trq`, `brk`, `rpm`) are normalised by the model with training statistics, so their
unit (N m, %, kPa, 1/min) passes through unchanged and is only recorded.
"""

from __future__ import annotations

import re
import unicodedata
from dataclasses import dataclass

from .schema import DataError

G0 = 9.80665  # standard gravity [m/s^2] (the g of an accelerometer calibrated in g)
KMH = 1.0 / 3.6
KNOT = 1852.0 / 3600.0  # exact, 1 international nautical mile = 1852 m (NMEA GNSS speed)
MPH = 0.44704  # exact, 1 mile = 1609.344 m
FOOT = 0.3048  # exact


@dataclass(frozen=True)
class Unit:
    """A unit of one quantity: SI value = file value x `factor`."""

    name: str  # how it is printed
    quantity: str
    factor: float
    aliases: tuple[str, ...]


UNITS: tuple[Unit, ...] = (
    Unit("m/s", "speed", 1.0, ("m/s", "mps", "ms-1", "m s-1", "m*s^-1", "m/sec", "meters/second", "metres/second",
                                "meter/second", "metre/second")),
    Unit("km/h", "speed", KMH, ("km/h", "kmh", "kph", "kmph", "km/hr", "kmh-1", "km h-1", "km/hour",
                                 "kilometers/hour", "kilometres/hour")),
    Unit("mph", "speed", MPH, ("mph", "mi/h", "mi/hr", "miles/h", "miles/hour")),
    Unit("ft/s", "speed", FOOT, ("ft/s", "fps")),
    Unit("kn", "speed", KNOT, ("kn", "kt", "kts", "knot", "knots")),
    Unit("m/s^2", "acceleration", 1.0, ("m/s^2", "m/s2", "m/s/s", "m/s²", "ms-2", "m s-2", "mps2", "m/sec^2")),
    Unit("g", "acceleration", G0, ("g", "gs", "g's")),
    Unit("mg", "acceleration", 1e-3 * G0, ("mg", "milli-g")),  # MEMS accelerometers report milli-g
    Unit("ft/s^2", "acceleration", FOOT, ("ft/s^2", "ft/s2", "ft/s²")),
    Unit("s", "time", 1.0, ("s", "sec", "secs", "second", "seconds", "epoch", "epoch s", "unix s")),
    Unit("ms", "time", 1e-3, ("ms", "msec", "millisecond", "milliseconds", "epoch ms")),
    Unit("us", "time", 1e-6, ("us", "µs", "μs", "usec", "microsecond", "microseconds")),
    Unit("ns", "time", 1e-9, ("ns", "nsec", "nanosecond", "nanoseconds")),
    Unit("m", "length", 1.0, ("m", "meter", "meters", "metre", "metres", "m asl", "m a.s.l.", "mamsl")),
    Unit("ft", "length", FOOT, ("ft", "feet", "foot")),
    Unit("km", "length", 1000.0, ("km",)),
)
# the quantity each physical contract column holds; other columns pass their unit through
QUANTITIES = {"vel": "speed", "acc": "acceleration", "time": "time", "alt": "length"}
SI_NAME = {"speed": "m/s", "acceleration": "m/s^2", "time": "s", "length": "m"}
_BY_ALIAS = {unicodedata.normalize("NFKC", a).casefold(): u for u in UNITS for a in u.aliases}
# a unit at the end of a header name: "Velocity [km/h]", "vx(m/s)", "Speed {mph}"
_BRACKETED = re.compile(r"^(?P<base>.*?)\s*[\[(\{](?P<unit>[^\[\](){}]*)[\])\}]\s*$")
# a last word that is a unit: "AccX Gs", "speed_kmh" (only accepted when it is a unit of the column)
_LAST_WORD = re.compile(r"^(?P<base>.*\S)[\s_](?P<unit>[A-Za-zµμ/^²0-9-]+)$")


@dataclass(frozen=True)
class Conversion:
    """How one column was read: its file unit and the factor applied (1 = passed through)."""

    column: str
    file_column: str
    unit: str  # the file's unit as written ("" when none was found)
    si_unit: str  # the unit after conversion ("" for command columns: passed through)
    factor: float
    source: str  # "header", "--columns", "assumed" or "stamps" (text time stamps, read as seconds)
    negated: bool = False  # --columns '<column>=-<file column>': the factor carries the sign

    def describe(self) -> str:
        if self.source == "stamps":
            return f"{self.column} <- '{self.file_column}' [text time stamps]: read as seconds from the first stamp"
        if self.si_unit and self.factor != 1.0:
            how = f"x {self.factor:.6g} -> {self.si_unit}"
        elif self.si_unit:
            how = "already SI"
        else:
            how = "passed through (a command: the model normalises it)"
        if self.negated:
            how = ("negated (--columns), " + how) if self.si_unit else "negated (--columns), otherwise passed through (a command)"
        unit = self.unit or "no unit"
        return f"{self.column} <- '{self.file_column}' [{unit}, {self.source}]: {how}"


def normalise_unit(text: str) -> str:
    return " ".join(unicodedata.normalize("NFKC", text).casefold().split())


def lookup(text: str) -> Unit | None:
    """The unit written as `text` (any alias, case-insensitive), or None."""
    return _BY_ALIAS.get(normalise_unit(text))


def known_units(quantity: str | None = None) -> str:
    """'m/s, km/h, mph, ft/s (speed); ...' for messages."""
    groups: dict[str, list[str]] = {}
    for u in UNITS:
        if quantity is None or u.quantity == quantity:
            groups.setdefault(u.quantity, []).append(u.name)
    return "; ".join(f"{', '.join(names)} ({q})" for q, names in groups.items())


# Bracketed words of logger channel names that qualify a channel but are no unit: its time reference or its
# source ('Time (UTC)', 'Speed (GPS)', 'Engine Torque (ECU)'). A channel so named has no unit in its header.
QUALIFIERS = frozenset({"utc", "gmt", "local", "gps", "gnss", "can", "obd", "obd2", "obdii", "ecu", "imu", "raw",
                        "filtered", "est", "estimated", "calc", "calculated"})


def split_header_unit(name: str) -> tuple[str, str | None]:
    """'Velocity [km/h]' -> ('Velocity', 'km/h'); 'vx(m/s)' -> ('vx', 'm/s'); 'Speed' -> ('Speed', None);
    'Time (UTC)' -> ('Time (UTC)', None): a QUALIFIERS word is part of the name, not a unit."""
    m = _BRACKETED.match(name.strip())
    if m and m.group("base") and normalise_unit(m.group("unit")).casefold() not in QUALIFIERS:
        return m.group("base"), m.group("unit").strip()
    return name.strip(), None


def last_word_unit(name: str, column: str) -> str | None:
    """A trailing word of `name` that is a unit of `column`'s quantity ('AccX Gs' -> 'Gs'), else None."""
    m = _LAST_WORD.match(name.strip())
    if not m or column not in QUANTITIES:
        return None
    unit = lookup(m.group("unit"))
    return m.group("unit") if unit is not None and unit.quantity == QUANTITIES[column] else None


def split_stated_unit(value: str) -> tuple[str, str | None]:
    """A `--columns` value 'Speed:kmh' -> ('Speed', 'kmh'); without ':' the unit is None."""
    name, sep, unit = value.rpartition(":")
    if not sep:
        return value, None
    return name.strip(), unit.strip()


def resolve(column: str, unit_text: str | None, where: str) -> Unit | None:
    """The unit of a physical `column` written as `unit_text`; raises DataError when unknown or of another quantity.

    Command columns accept any unit (None is returned: nothing to convert). `where` names the origin for
    messages, e.g. "drive.csv: column 'vel' (file column 'Speed [furlong/h]')".
    """
    quantity = QUANTITIES.get(column)
    if unit_text is None or quantity is None:
        return None
    unit = lookup(unit_text)
    if unit is None:
        raise DataError(f"{where}: unknown unit '{unit_text}' for {column} ({quantity}); known units: "
                        f"{known_units(quantity)}; state one with --columns {column}=<file column>:<unit>")
    if unit.quantity != quantity:
        raise DataError(f"{where}: unit '{unit_text}' is a unit of {unit.quantity}, but {column} is a {quantity}; "
                        f"known units: {known_units(quantity)}")
    return unit
