# The one table of what the panel's LEDs show: every daemon state, teach state and fault, each distinct.
"""LED displays for the operator.

Colours carry one meaning each, so a display can be read without the table:

- GREEN: the cell is (or can be) producing;
- AMBER: the robot is busy with something other than assembly, or the operator has to act;
- BLUE: teaching is in progress (every teach display has blue, no other display has);
- RED: something is wrong (a fault, a refusal, a failed teach).

Patterns come from firmware_io.panel.leds (SOLID, BLINK_SLOW 1 Hz, BLINK_FAST 4 Hz, DOUBLE_BLINK). The
driver restarts the rhythm when the display changes, so a new display lights all its LEDs at once.

Every entry of LED_TABLE is distinct as a display (tests/test_leds.py checks it), and ``markdown_table()``
renders the table for the README. The daemon picks an ``Indication`` and shows ``display_for(indication)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from types import MappingProxyType

from firmware_io.panel.dio_frames import LedColour
from firmware_io.panel.leds import LedPattern

G, A, R, B = LedColour.GREEN, LedColour.AMBER, LedColour.RED, LedColour.BLUE
SOLID, SLOW, FAST, DOUBLE = LedPattern.SOLID, LedPattern.BLINK_SLOW, LedPattern.BLINK_FAST, \
    LedPattern.DOUBLE_BLINK


class Indication(Enum):
    """Everything the panel can tell the operator. The value is the name used in logs and STATUS=."""

    # daemon
    STARTING = "starting"
    IDLE = "idle"
    CALIBRATING = "calibrating"
    TARGET_PRACTICE = "target_practice"
    ASSEMBLING = "assembling"
    ASSEMBLY_REFUSED = "assembly_refused"
    STOPPING = "stopping"
    # teach flow
    TEACH_WAIT_SUBSTRATE = "teach_wait_substrate"
    TEACH_SCANNING = "teach_scanning"
    TEACH_WAIT_COMPONENT = "teach_wait_component"
    TEACH_WAIT_COMPONENT_OR_FINISH = "teach_wait_component_or_finish"
    TEACH_WAIT_FINISH = "teach_wait_finish"
    TEACH_SCAN_MISSED = "teach_scan_missed"
    TEACH_LEARN_COMPONENT = "teach_learn_component"
    TEACH_SAVING = "teach_saving"
    TEACH_DONE = "teach_done"
    TEACH_CANCELLED = "teach_cancelled"
    # teach failures (the old template stays)
    TEACH_FAILED_SCAN = "teach_failed_scan"
    TEACH_FAILED_IMAGING = "teach_failed_imaging"
    TEACH_FAILED_COMPONENT = "teach_failed_component"
    TEACH_FAILED_SAVE = "teach_failed_save"
    TEACH_FAILED_PANEL = "teach_failed_panel"
    # safe stop (no motion) per device
    SAFE_STOP_ROBOT = "safe_stop_robot"
    SAFE_STOP_ENCODER = "safe_stop_encoder"
    SAFE_STOP_CAMERA = "safe_stop_camera"
    SAFE_STOP_PANEL = "safe_stop_panel"
    SAFE_STOP_OTHER = "safe_stop_other"


@dataclass(frozen=True)
class Entry:
    display: Mapping[LedColour, LedPattern]
    meaning: str       # what the cell is doing, for the operator
    action: str        # what the operator does now ("" = nothing)
    group: str         # README section


def _e(display: dict[LedColour, LedPattern], meaning: str, action: str, group: str) -> Entry:
    return Entry(MappingProxyType(dict(display)), meaning, action, group)


_DAEMON, _TEACH, _TEACH_FAIL, _STOP = "daemon", "teaching", "teach failure", "safe stop"

LED_TABLE: Mapping[Indication, Entry] = MappingProxyType({
    Indication.STARTING: _e({A: SLOW}, "starting up: devices, compiled kernels, stored template", "wait",
                            _DAEMON),
    Indication.IDLE: _e({G: SLOW}, "ready, not assembling (no template for the product yet, or paused)",
                        "hold TEACH to teach the product", _DAEMON),
    Indication.CALIBRATING: _e({A: FAST}, "calibrating: the robot puts targets on the belt",
                               "keep clear of the robot", _DAEMON),
    Indication.TARGET_PRACTICE: _e({A: DOUBLE}, "target practice: robot -> scanner -> robot check",
                                   "keep clear of the robot", _DAEMON),
    Indication.ASSEMBLING: _e({G: SOLID}, "assembling products", "feed substrates; hold TEACH to re-teach",
                              _DAEMON),
    Indication.ASSEMBLY_REFUSED: _e({A: SOLID, R: SLOW},
                                    "assembly refused: target practice error over the limit, or no usable "
                                    "template", "see the log; recalibrate or teach", _DAEMON),
    Indication.STOPPING: _e({G: FAST}, "stopping: finishing the motion in hand", "wait", _DAEMON),

    Indication.TEACH_WAIT_SUBSTRATE: _e({B: SOLID}, "teaching: waiting for the bare substrate",
                                        "put the bare substrate on the belt, press TEACH", _TEACH),
    Indication.TEACH_SCANNING: _e({B: FAST}, "teaching: waiting for the scan", "wait; keep the belt clear",
                                  _TEACH),
    Indication.TEACH_WAIT_COMPONENT: _e({B: SOLID, A: SOLID}, "teaching: waiting for the next component",
                                        "take the substrate off, add ONE component by hand, put it back on "
                                        "the belt, press TEACH", _TEACH),
    Indication.TEACH_WAIT_COMPONENT_OR_FINISH: _e({B: SOLID, A: SOLID, G: SLOW},
                                                  "teaching: add another component, or finish",
                                                  "add one component and press TEACH, or hold TEACH to "
                                                  "finish", _TEACH),
    Indication.TEACH_WAIT_FINISH: _e({B: SOLID, G: SLOW}, "teaching: every component of the product is in",
                                     "hold TEACH to finish (the robot then learns the component)", _TEACH),
    Indication.TEACH_SCAN_MISSED: _e({B: SOLID, R: FAST}, "teaching: no scan came (nothing passed the "
                                     "scanner in time)", "put the substrate on the belt again, press TEACH",
                                     _TEACH),
    Indication.TEACH_LEARN_COMPONENT: _e({B: SLOW, A: FAST}, "teaching: the robot puts one component from "
                                         "the dispenser on the belt to learn it", "keep clear of the robot",
                                         _TEACH),
    Indication.TEACH_SAVING: _e({B: SLOW, G: FAST}, "teaching: building and saving the template", "wait",
                                _TEACH),
    Indication.TEACH_DONE: _e({B: SOLID, G: SOLID}, "teaching done: the new template is saved", "", _TEACH),
    Indication.TEACH_CANCELLED: _e({B: DOUBLE}, "teaching cancelled: the old template is unchanged", "",
                                   _TEACH),

    Indication.TEACH_FAILED_SCAN: _e({B: SLOW, R: SOLID}, "teaching failed: scans missed repeatedly",
                                     "check belt, camera and encoder; teach again", _TEACH_FAIL),
    Indication.TEACH_FAILED_IMAGING: _e({B: SOLID, R: SOLID}, "teaching failed: no substrate or no added "
                                        "component found in the scans", "teach again; add one component "
                                        "per press", _TEACH_FAIL),
    Indication.TEACH_FAILED_COMPONENT: _e({B: FAST, R: SOLID}, "teaching failed: the component-learning "
                                          "stage (robot, dispenser or component scan)",
                                          "check the dispenser; teach again", _TEACH_FAIL),
    Indication.TEACH_FAILED_SAVE: _e({B: DOUBLE, R: SOLID}, "teaching failed: the template could not be "
                                     "built or saved", "see the log (disk full?); teach again", _TEACH_FAIL),
    Indication.TEACH_FAILED_PANEL: _e({B: SOLID, R: DOUBLE}, "teaching failed: the panel was lost (shown "
                                      "once the panel is back)", "check the panel cable; teach again",
                                      _TEACH_FAIL),

    Indication.SAFE_STOP_ROBOT: _e({R: FAST}, "safe stop: robot link lost or robot error", "check the robot "
                                   "and its cable; restart", _STOP),
    Indication.SAFE_STOP_ENCODER: _e({R: DOUBLE}, "safe stop: belt encoder fault", "check the encoder; "
                                     "restart", _STOP),
    Indication.SAFE_STOP_CAMERA: _e({R: SLOW}, "safe stop: camera fault", "check the camera; restart",
                                    _STOP),
    Indication.SAFE_STOP_PANEL: _e({R: SOLID, A: SOLID}, "safe stop: panel fault (shown once the panel is "
                                   "back)", "check the panel cable; restart", _STOP),
    Indication.SAFE_STOP_OTHER: _e({R: SOLID}, "safe stop: another fault (see the log)", "see the log; "
                                   "restart", _STOP),
})

SAFE_STOP_BY_DEVICE: Mapping[str, Indication] = MappingProxyType({
    "robot": Indication.SAFE_STOP_ROBOT,
    "encoder": Indication.SAFE_STOP_ENCODER,
    "camera": Indication.SAFE_STOP_CAMERA,
    "panel": Indication.SAFE_STOP_PANEL,
})


def display_for(indication: Indication) -> dict[LedColour, LedPattern]:
    """The display to pass to PanelDriver.set_leds()."""
    return dict(LED_TABLE[indication].display)


def safe_stop_for(device: str) -> Indication:
    """The safe-stop indication of a device ("robot", "encoder", "camera", "panel"; anything else: other)."""
    return SAFE_STOP_BY_DEVICE.get(device, Indication.SAFE_STOP_OTHER)


def display_key(display: Mapping[LedColour, LedPattern]) -> frozenset[tuple[LedColour, LedPattern]]:
    """A display as a comparable value (OFF LEDs left out, as the driver does)."""
    return frozenset((LedColour(c), LedPattern(p)) for c, p in display.items()
                     if LedPattern(p) is not LedPattern.OFF)


def lit_colours(display: Mapping[LedColour, LedPattern]) -> frozenset[LedColour]:
    """Colours that are on in the display's first instant (every pattern starts lit)."""
    return frozenset(c for c, _ in display_key(display))


def find_indication(display: Mapping[LedColour, LedPattern]) -> Indication | None:
    """The indication showing this display, or None."""
    key = display_key(display)
    for ind, entry in LED_TABLE.items():
        if display_key(entry.display) == key:
            return ind
    return None


_PATTERN_WORDS = {SOLID: "on", SLOW: "slow blink (1 Hz)", FAST: "fast blink (4 Hz)", DOUBLE: "double blink"}
_COLOUR_ORDER = (G, A, R, B)


def describe(display: Mapping[LedColour, LedPattern]) -> str:
    """"green on, red fast blink (4 Hz)"; "all off" for an empty display."""
    parts = [f"{c.name.lower()} {_PATTERN_WORDS[display[c]]}" for c in _COLOUR_ORDER
             if c in display and display[c] is not LedPattern.OFF]
    return ", ".join(parts) or "all off"


def markdown_table() -> str:
    """The LED table for the README (operators): one row per indication, grouped, with what to do."""
    cols = " | ".join(c.name.capitalize() for c in _COLOUR_ORDER)
    lines = [f"| State | {cols} | Meaning | What to do |", "|---|" + "---|" * (len(_COLOUR_ORDER) + 2)]
    cell = {SOLID: "on", SLOW: "slow", FAST: "fast", DOUBLE: "double"}
    group = None
    for ind, entry in LED_TABLE.items():
        if entry.group != group:
            group = entry.group
            lines.append(f"| **{group}** |" + " |" * (len(_COLOUR_ORDER) + 2))
        leds = " | ".join(cell.get(entry.display.get(c, LedPattern.OFF), "") for c in _COLOUR_ORDER)
        lines.append(f"| `{ind.value}` | {leds} | {entry.meaning} | {entry.action} |")
    lines.append("")
    lines.append("on = steady; slow = 1 Hz blink; fast = 4 Hz blink; double = two short flashes every 1.5 s; "
                 "empty = off. Green: producing; amber: robot busy / act now; blue: teaching; red: fault.")
    return "\n".join(lines) + "\n"
