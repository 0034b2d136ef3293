"""A JSBSim aircraft with its own flight control system bypassed: the allocator's surfaces are what it flies.

A JSBSim model's ``<flight_control>`` writes the surface position properties (``fcs/elevator-pos-rad`` …) every
frame from the pilot's commands, so a position set from outside is overwritten. :func:`passthrough_model` makes a
copy of the installed model's XML (never the installed file) in which:

1. every FCS component that writes one of the driven properties (an ``<output>`` of that name, or a component
   named after it) is removed, so the property keeps the value the simulator sets; what the model computes from
   the position still runs where something reads it (5.). The engines'
   throttle positions (``fcs/throttle-pos-norm[i]``) are held the same way: the simulator keeps them at their
   trim value (nobody moves the throttle in these runs), which also takes the F-22's 1 s throttle lag filter and
   its post-stall FADEC boost out of the loop (a lag filter cannot be started settled after a JSBSim reset);
2. driven properties the FCS does not bind itself (e.g. the F-22's ``fcs/tvc-pos-rad``) are declared as interface
   properties, and so is the switch below;
3. every remaining channel executes only while ``mpca/fcs-active`` is 1: the identification evaluates the model
   with integration suspended, and a channel that ran then would advance its filters (the F-22's leading-edge
   flap lead-lag) once per evaluation;
4. ``<output>`` elements (CSV logs JSBSim would write into the working directory) are dropped;
5. every remaining FCS component whose outputs nothing reads is dropped, and so is a channel left empty: the
   upstream parts of the bypassed channels (the F-22's pitch and lateral control laws, 75 components that made
   an integration step cost 41 µs instead of 31), the T-38's flap normaliser. A component is kept if one of its
   outputs is read outside the FCS (the rest of the aircraft file, the engine and system files it names), by a
   kept component, or by JSBSim's own code (:data:`CXX_READ`), or is not an ``fcs/`` property, or if it draws
   random numbers. What is dropped computed nothing the model uses: the flight is the same to the bit.

Everything else (mass, aerodynamics, propulsion, the FCS that is read: the F-22's thrust normalisation,
leading-edge flaps, gear) is the model as its authors wrote it. Pure: XML text in, XML text out; the shell writes
it into a temporary directory.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET

FCS_ACTIVE = "mpca/fcs-active"
# Surface positions JSBSim's FGFCS binds itself (FGFCS::bind); any other driven property is declared.
FCS_BOUND = re.compile(r"fcs/(left-aileron|right-aileron|elevator|rudder|flap|speedbrake|spoiler)-pos-(rad|deg|norm)")
# FCS properties JSBSim's C++ reads directly (FGPropulsion: the engine controls; FGLGear: brakes, steering):
# whatever writes them stays, though no XML reads them.
CXX_READ = re.compile(r"fcs/((throttle|mixture|advance|feather)-pos-norm|steer-pos-deg)(\[\d+\])?"
                      r"|fcs/(left|right|center)-brake-cmd-norm|fcs/wing-fold-pos-norm")
# A property name as the XML mentions it (in <input>, <property>, a switch's test, a gain, an attribute …).
PROPERTY_TOKEN = re.compile(r"[A-Za-z_][\w.\-]*(?:/[\w.\-]+)+(?:\[\d+\])?")


class ModelError(ValueError):
    """An aircraft file that cannot be made into a pass-through model; the message names what is wrong."""


def component_property(name: str) -> str:
    """The property a JSBSim FCS component's name stands for (JSBSim: lower case, spaces to '-', 'fcs/' prefix)."""
    text = name.strip().lower().replace(" ", "-")
    return text if "/" in text else "fcs/" + text


def _canonical(prop: str) -> str:
    """``name[0]`` and ``name`` are the same JSBSim property."""
    return prop[:-3] if prop.endswith("[0]") else prop


def _writes(component: ET.Element) -> set[str]:
    outs = {_canonical(o.text.strip()) for o in component.findall("output") if o.text}
    if component.get("name"):
        outs.add(component_property(component.get("name")))
    return outs


def properties_read(element: ET.Element) -> set[str]:
    """Every property name the element's texts and attributes mention, lower case (over-counting is harmless: it
    only keeps more of the FCS)."""
    found: set[str] = set()
    for el in element.iter():
        for text in (el.text or "", *el.attrib.values()):
            found.update(_canonical(t.lower()) for t in PROPERTY_TOKEN.findall(text))
    return found


def _draws_random(component: ET.Element) -> bool:
    """A sensor's noise or a random function: JSBSim draws them from one generator, so dropping one would shift
    the draws of the others."""
    return any(el.tag in ("noise", "random", "urandom") for el in component.iter())


def _prune(fcs: ET.Element, read_outside: set[str]) -> list[str]:
    """Drop the components whose outputs nothing reads (module docstring, 5.) and the channels left empty; returns
    the names dropped. Liveness grows from what is read outside the FCS, so a dead loop (an integrator and its
    anti-windup) goes as a whole."""
    components = [(channel, c) for channel in fcs.findall("channel") for c in channel if c.tag != "property"]
    reads = {c: properties_read(c) for _, c in components}
    writes = {c: {p.lower() for p in _writes(c)} for _, c in components}
    needed, live, grown = set(read_outside), set(), True
    while grown:
        grown = False
        for _, c in components:
            if c not in live and (not writes[c] or _draws_random(c) or any(
                    not p.startswith("fcs/") or CXX_READ.fullmatch(p) or p in needed for p in writes[c])):
                live.add(c)
                needed |= reads[c]
                grown = True
    dropped = []
    for channel, c in components:
        if c not in live:
            channel.remove(c)
            dropped.append(c.get("name"))
    for channel in fcs.findall("channel"):
        if all(c.tag == "property" for c in channel):
            fcs.remove(channel)
    return dropped


def throttle_positions(root: ET.Element) -> list[str]:
    """The throttle position property of each engine of the model (JSBSim's FGFCS binds them)."""
    engines = root.find("propulsion")
    n = 0 if engines is None else len(engines.findall("engine"))
    return [f"fcs/throttle-pos-norm[{i}]" for i in range(n)]


def _declare(parent: ET.Element, name: str, value: float) -> None:
    el = ET.Element("property", {"value": repr(float(value))})
    el.text = name
    parent.insert(0, el)


def passthrough_model(xml_text: str, driven: list[str], read_elsewhere: set[str] = frozenset()
                      ) -> tuple[str, list[str], list[str], list[str]]:
    """The pass-through copy of an aircraft file (module docstring), the names of the components removed because
    they write a held property, the names of those dropped because nothing reads them, and the engines' throttle
    position properties (held by the simulator too).

    ``driven``: the surface position properties the simulator sets; ``read_elsewhere``: the properties the engine
    and system files the aircraft names read (:func:`properties_read`, lower case). Raises :class:`ModelError` if
    the text is not XML, has no ``<flight_control>``, a driven property is never read by the aerodynamics (a typo in
    the vehicle file), or a channel already has an ``execute`` switch.
    """
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError as err:
        raise ModelError(f"not valid XML: {err}") from None
    fcs = root.find("flight_control")
    if fcs is None:
        raise ModelError("no <flight_control> element")
    throttles = throttle_positions(root)
    held = {_canonical(p) for p in driven + throttles}
    removed: list[str] = []
    for channel in fcs.findall("channel"):
        if channel.get("execute") is not None:
            raise ModelError(f"channel {channel.get('name')!r} already has execute={channel.get('execute')!r}")
        channel.set("execute", FCS_ACTIVE)
        for component in list(channel):
            if component.tag != "property" and _writes(component) & held:
                channel.remove(component)
                removed.append(component.get("name", component.tag))
    aero = root.find("aerodynamics")
    read = set() if aero is None else {el.text.strip() for el in aero.iter() if el.text and el.text.strip()}
    for prop in driven:
        if prop not in read:
            raise ModelError(f"driven property {prop!r}: the aerodynamics never read it")
    for prop in reversed([p for p in driven if not FCS_BOUND.fullmatch(p)]):
        _declare(fcs, prop, 0.0)
    _declare(fcs, FCS_ACTIVE, 1.0)
    for output in root.findall("output"):
        root.remove(output)
    outside = set(read_elsewhere).union(*(properties_read(el) for el in root if el is not fcs))
    dropped = _prune(fcs, outside)
    return ET.tostring(root, encoding="unicode"), removed, dropped, throttles
