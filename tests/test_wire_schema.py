"""The wire schema (schemas/mpca.xml) and its committed codec: regeneration is byte-identical, every message fits a
MAVLink 2 payload at its largest, the id block is free, CRC_EXTRA rejects a peer built from another schema, and the
enums of mpca.schemas.contract mirror the dialect's."""
import importlib.util
import re
import shutil
import xml.etree.ElementTree as ET
from importlib.metadata import version
from pathlib import Path

import pymavlink
import pytest

from mpca.schemas import generate, wire
from mpca.schemas import mavlink_mpca as mav
from mpca.schemas.contract import FailureKind

ID_BLOCK = range(53000, 53010)
MPCA_MESSAGES = ("MPCA_EFFECTIVENESS", "MPCA_ACTUATOR_STATE", "MPCA_DEMAND", "MPCA_FAILURE",
                 "MPCA_SURFACE_COMMANDS", "MPCA_ALLOCATOR_STATUS")
INCLUDES = ("mpca.xml", "common.xml", "standard.xml", "minimal.xml")


def message_class(name):
    return mav.mavlink_map[getattr(mav, f"MAVLINK_MSG_ID_{name}")]


def load_module(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_regenerating_gives_the_committed_codec(tmp_path):
    committed = generate.CODEC_PY.read_text(encoding="utf-8")
    made_with = re.search(r"pymavlink (\S+) mavgen", committed.splitlines()[0]).group(1)
    fresh = generate.generate(tmp_path / generate.CODEC_NAME).read_text(encoding="utf-8")
    assert fresh == committed, (
        f"schemas/mavlink_mpca.py is not what mavgen makes of schemas/mpca.xml (committed with pymavlink {made_with}, "
        f"installed {version('pymavlink')}): run `python -m mpca.schemas.generate` and commit the result")


def test_every_custom_message_packs_at_its_maximum_size_within_255_bytes():
    packer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    for name in MPCA_MESSAGES:
        cls = message_class(name)
        largest = {"uint8_t": 0xFF, "uint16_t": 0xFFFF, "uint32_t": 0xFFFFFFFF, "uint64_t": 2**64 - 1,
                   "float": -3.0e38}
        args = [[largest[t]] * n if n else largest[t] for t, n in zip(cls.fieldtypes, _array_lengths(cls))]
        frame = cls(*args).pack(packer)
        payload = len(frame) - mav.HEADER_LEN_V2 - 2
        assert payload == cls.unpacker.size <= 255, (name, payload)
        assert mav.mavlink_map[cls.id].crc_extra == cls.crc_extra


def _array_lengths(cls):
    """Array length per field in XML order (0 for scalars)."""
    by_wire_order = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    return [by_wire_order[name] for name in cls.fieldnames]


def test_payload_sizes_are_the_documented_ones():
    sizes = {name: message_class(name).unpacker.size for name in MPCA_MESSAGES}
    assert sizes == {"MPCA_EFFECTIVENESS": 125, "MPCA_ACTUATOR_STATE": 81, "MPCA_DEMAND": 151, "MPCA_FAILURE": 22,
                     "MPCA_SURFACE_COMMANDS": 78, "MPCA_ALLOCATOR_STATUS": 130}


def test_fields_added_as_extensions_keep_crc_extra():
    """MPCA_DEMAND.failure_mask and the status's rejected_more_causes and active_run_id are MAVLink 2 extensions:
    the CRC_EXTRA of both messages is the one peers built before them have."""
    assert (message_class("MPCA_DEMAND").crc_extra, message_class("MPCA_ALLOCATOR_STATUS").crc_extra) == (206, 110)


def test_message_ids_are_in_one_private_block_clear_of_every_shipped_dialect():
    ours = {message_class(name).id for name in MPCA_MESSAGES}
    assert ours <= set(ID_BLOCK)
    assert {i for i in mav.mavlink_map if i in ID_BLOCK} == ours  # nothing else of the included XML in the block
    dialects = sorted((Path(pymavlink.__file__).parent / "dialects" / "v20").glob("*.xml"))
    assert len(dialects) > 10, dialects
    for xml in dialects:
        ids = {int(m.get("id")) for m in ET.parse(xml).getroot().iter("message")}
        assert not ids & set(ID_BLOCK), f"{xml.name} uses ids {sorted(ids & set(ID_BLOCK))}"


def test_a_frame_from_a_different_schema_is_rejected_by_crc_extra(tmp_path):
    for name in INCLUDES:
        shutil.copy(generate.SCHEMAS_DIR / name, tmp_path / name)
    xml = tmp_path / "mpca.xml"
    text = xml.read_text(encoding="utf-8")
    changed = text.replace('<field type="uint8_t" name="preview_count">', '<field type="int8_t" name="preview_count">')
    assert changed != text
    xml.write_text(changed, encoding="utf-8")
    other = load_module(generate.generate(tmp_path / "other" / generate.CODEC_NAME, xml), "mavlink_mpca_other")
    assert other.MAVLink_mpca_demand_message.crc_extra != mav.MAVLink_mpca_demand_message.crc_extra
    frame = other.MAVLink_mpca_demand_message(1, 2, 3, 0, 1, [0.1, 0.2, 0.3], [0.5] * 30).pack(
        other.MAVLink(None, srcSystem=1, srcComponent=25))
    assert other.MAVLink(None).parse_buffer(frame)[0].get_type() == "MPCA_DEMAND"  # its own codec accepts it
    with pytest.raises(wire.WireError) as err:
        wire.parse_packet(frame)
    assert err.value.cause is wire.RejectCause.BAD_CRC


@pytest.mark.parametrize("enum, prefix", [(wire.RejectCause, "MPCA_REJECT_CAUSE_"), (wire.Method, "MPCA_METHOD_"),
                                          (wire.StatusFlags, "MPCA_STATUS_FLAGS_"),
                                          (wire.DemandFlags, "MPCA_DEMAND_FLAGS_"),
                                          (FailureKind, "MPCA_FAILURE_KIND_")])
def test_python_enums_mirror_the_dialect(enum, prefix):
    root = ET.parse(generate.MPCA_XML).getroot()
    entries = next(e for e in root.iter("enum") if e.get("name") == prefix.rstrip("_")).iter("entry")
    in_xml = {x.get("name")[len(prefix):]: int(x.get("value")) for x in entries}
    in_python = {e.name: int(e.value) for e in enum if e.name != "NONE" or "NONE" in in_xml}
    assert in_python == in_xml


def test_vendored_includes_are_the_ones_the_codec_was_made_from():
    header = mav.__doc__
    assert "mpca.xml,common.xml,standard.xml,minimal.xml" in header
    for name in INCLUDES:
        assert (generate.SCHEMAS_DIR / name).is_file(), name
