"""The A2L (ASAM MCD-2 MC, ASAP2 1.70 or 1.71) of the controller, generated from the slave's own memory map.

PROJECT/MODULE with the standard XCP A2ML (protocol layer 1.0 and XCP on CAN 1.0, as ASAM publishes them),
MOD_PAR (EPK at ADDR_EPK; a MEMORY_SEGMENT for the calibration area with its two pages and one for the
measurement area; the ID strings, EPK included, are read by address and in no segment: a ROM segment without
XCP pages beside a two-page one is a layout CANape is known to trip on),
MOD_COMMON (Intel byte order, byte alignment), IF_DATA XCP (protocol layer, dynamic DAQ with its one 10 ms
event, PAG, XCP_ON_CAN with the DBC's IDs at 500 kbit/s), one CHARACTERISTIC per parameter (store limits
as the A2L limits), one MEASUREMENT per signal, a COMPU_METHOD per unit, the RECORD_LAYOUTs and one GROUP
per controller block. Pure text generation: ``a2l_text(memory)``.
"""

from __future__ import annotations

import re

from controller_svc.xcp.core.daq import DaqConfig
from controller_svc.xcp.core.memory import A2L_NAME, EVENT_NAME, EVENT_SHORT_NAME, MemoryMap
from controller_svc.xcp.core.protocol import MAX_CTO, MAX_DTO, Cmd
from hil.core.numbers import fmt

# 1.70 by default: CANape 14 refuses 1.71 files ("A2L V1.71 is not supported"), and nothing here needs 1.71.
ASAP2_VERSIONS = {"1.70": (1, 70), "1.71": (1, 71)}
DEFAULT_ASAP2_VERSION = "1.70"
_A2L_TYPE = {"f32": "FLOAT32_IEEE", "i32": "SLONG", "u32": "ULONG"}
_RECORD_LAYOUT = {"f32": "RL_FLOAT32", "i32": "RL_SLONG", "u32": "RL_ULONG"}
_TIMESTAMP_UNIT = {0: "UNIT_1NS", 1: "UNIT_10NS", 2: "UNIT_100NS", 3: "UNIT_1US", 4: "UNIT_10US", 5: "UNIT_100US",
                   6: "UNIT_1MS", 7: "UNIT_10MS", 8: "UNIT_100MS", 9: "UNIT_1S"}
_TIMESTAMP_SIZE = {1: "SIZE_BYTE", 2: "SIZE_WORD", 4: "SIZE_DWORD"}
# Commands the slave implements beyond the mandatory CONNECT, DISCONNECT, GET_STATUS, SYNCH.
OPTIONAL_COMMANDS = (
    Cmd.GET_COMM_MODE_INFO, Cmd.GET_ID, Cmd.SET_MTA, Cmd.UPLOAD, Cmd.SHORT_UPLOAD, Cmd.BUILD_CHECKSUM,
    Cmd.DOWNLOAD, Cmd.DOWNLOAD_NEXT, Cmd.SET_CAL_PAGE, Cmd.GET_CAL_PAGE, Cmd.GET_PAG_PROCESSOR_INFO,
    Cmd.COPY_CAL_PAGE, Cmd.SET_DAQ_PTR, Cmd.WRITE_DAQ, Cmd.SET_DAQ_LIST_MODE, Cmd.GET_DAQ_LIST_MODE,
    Cmd.START_STOP_DAQ_LIST, Cmd.START_STOP_SYNCH, Cmd.GET_DAQ_CLOCK, Cmd.GET_DAQ_PROCESSOR_INFO,
    Cmd.GET_DAQ_RESOLUTION_INFO, Cmd.GET_DAQ_EVENT_INFO, Cmd.FREE_DAQ, Cmd.ALLOC_DAQ, Cmd.ALLOC_ODT,
    Cmd.ALLOC_ODT_ENTRY, Cmd.SET_REQUEST, Cmd.GET_SEGMENT_INFO, Cmd.GET_PAGE_INFO, Cmd.CLEAR_DAQ_LIST,
    Cmd.TRANSPORT_LAYER_CMD, Cmd.USER_CMD,
)

GROUP_TITLES = {
    "vehicle": "vehicle model beliefs (Table 2)",
    "steering_ratio": "variable steering ratio, eqs. (8)-(11)",
    "feedforward": "feedforward and intention, eqs. (12)-(23)",
    "smc": "sliding-mode yaw control, eqs. (28)-(33)",
    "tyre": "tyre model, eq. (47)",
    "coordination": "coordination, eqs. (41)-(53)",
    "allocation": "torque allocation QP, eqs. (54)-(59)",
    "motor": "in-wheel motors",
    "limits": "actuator limits",
    "mpc": "MPC baseline",
    "supervisor": "input supervision and degraded mode",
    "references": "references, eqs. (18), (19), (24)-(27)",
    "inputs": "decoded inputs",
    "errors": "tracking errors",
    "commands": "actuator commands sent",
    "status": "controller status",
}

XCP_A2ML = r"""
/* XCP protocol layer 1.0 and XCP on CAN 1.0: the ASAP2 meta language ASAM publishes with XCP. */
struct Protocol_Layer {
  uint; /* XCP protocol layer version, e.g. "1.0" = 0x0100 */
  uint; /* T1 [ms] */
  uint; /* T2 [ms] */
  uint; /* T3 [ms] */
  uint; /* T4 [ms] */
  uint; /* T5 [ms] */
  uint; /* T6 [ms] */
  uint; /* T7 [ms] */
  uchar; /* MAX_CTO */
  uint; /* MAX_DTO */
  enum { "BYTE_ORDER_MSB_LAST" = 0, "BYTE_ORDER_MSB_FIRST" = 1 };
  enum { "ADDRESS_GRANULARITY_BYTE" = 1, "ADDRESS_GRANULARITY_WORD" = 2, "ADDRESS_GRANULARITY_DWORD" = 4 };
  taggedstruct {
    ("OPTIONAL_CMD" enum {
      "GET_COMM_MODE_INFO" = 0xFB, "GET_ID" = 0xFA, "SET_REQUEST" = 0xF9, "GET_SEED" = 0xF8, "UNLOCK" = 0xF7,
      "SET_MTA" = 0xF6, "UPLOAD" = 0xF5, "SHORT_UPLOAD" = 0xF4, "BUILD_CHECKSUM" = 0xF3,
      "TRANSPORT_LAYER_CMD" = 0xF2, "USER_CMD" = 0xF1, "DOWNLOAD" = 0xF0, "DOWNLOAD_NEXT" = 0xEF,
      "DOWNLOAD_MAX" = 0xEE, "SHORT_DOWNLOAD" = 0xED, "MODIFY_BITS" = 0xEC, "SET_CAL_PAGE" = 0xEB,
      "GET_CAL_PAGE" = 0xEA, "GET_PAG_PROCESSOR_INFO" = 0xE9, "GET_SEGMENT_INFO" = 0xE8, "GET_PAGE_INFO" = 0xE7,
      "SET_SEGMENT_MODE" = 0xE6, "GET_SEGMENT_MODE" = 0xE5, "COPY_CAL_PAGE" = 0xE4, "CLEAR_DAQ_LIST" = 0xE3,
      "SET_DAQ_PTR" = 0xE2, "WRITE_DAQ" = 0xE1, "SET_DAQ_LIST_MODE" = 0xE0, "GET_DAQ_LIST_MODE" = 0xDF,
      "START_STOP_DAQ_LIST" = 0xDE, "START_STOP_SYNCH" = 0xDD, "GET_DAQ_CLOCK" = 0xDC, "READ_DAQ" = 0xDB,
      "GET_DAQ_PROCESSOR_INFO" = 0xDA, "GET_DAQ_RESOLUTION_INFO" = 0xD9, "GET_DAQ_LIST_INFO" = 0xD8,
      "GET_DAQ_EVENT_INFO" = 0xD7, "FREE_DAQ" = 0xD6, "ALLOC_DAQ" = 0xD5, "ALLOC_ODT" = 0xD4,
      "ALLOC_ODT_ENTRY" = 0xD3, "PROGRAM_START" = 0xD2, "PROGRAM_CLEAR" = 0xD1, "PROGRAM" = 0xD0,
      "PROGRAM_RESET" = 0xCF, "GET_PGM_PROCESSOR_INFO" = 0xCE, "GET_SECTOR_INFO" = 0xCD,
      "PROGRAM_PREPARE" = 0xCC, "PROGRAM_FORMAT" = 0xCB, "PROGRAM_NEXT" = 0xCA, "PROGRAM_MAX" = 0xC9,
      "PROGRAM_VERIFY" = 0xC8, "WRITE_DAQ_MULTIPLE" = 0xC7
    })*;
    "COMMUNICATION_MODE_SUPPORTED" taggedunion {
      "BLOCK" taggedstruct {
        "SLAVE";
        "MASTER" struct {
          uchar; /* MAX_BS */
          uchar; /* MIN_ST */
        };
      };
      "INTERLEAVED" uchar; /* QUEUE_SIZE */
    };
    "SEED_AND_KEY_EXTERNAL_FUNCTION" char[256];
  };
};

struct Daq {
  enum { "STATIC" = 0, "DYNAMIC" = 1 };
  uint; /* MAX_DAQ */
  uint; /* MAX_EVENT_CHANNEL */
  uchar; /* MIN_DAQ */
  enum {
    "OPTIMISATION_TYPE_DEFAULT" = 0, "OPTIMISATION_TYPE_ODT_TYPE_16" = 1, "OPTIMISATION_TYPE_ODT_TYPE_32" = 2,
    "OPTIMISATION_TYPE_ODT_TYPE_64" = 3, "OPTIMISATION_TYPE_ODT_TYPE_ALIGNMENT" = 4,
    "OPTIMISATION_TYPE_MAX_ENTRY_SIZE" = 5
  };
  enum { "ADDRESS_EXTENSION_FREE" = 0, "ADDRESS_EXTENSION_ODT" = 1, "ADDRESS_EXTENSION_DAQ" = 3 };
  enum {
    "IDENTIFICATION_FIELD_TYPE_ABSOLUTE" = 0, "IDENTIFICATION_FIELD_TYPE_RELATIVE_BYTE" = 1,
    "IDENTIFICATION_FIELD_TYPE_RELATIVE_WORD" = 2, "IDENTIFICATION_FIELD_TYPE_RELATIVE_WORD_ALIGNED" = 3
  };
  enum {
    "GRANULARITY_ODT_ENTRY_SIZE_DAQ_BYTE" = 1, "GRANULARITY_ODT_ENTRY_SIZE_DAQ_WORD" = 2,
    "GRANULARITY_ODT_ENTRY_SIZE_DAQ_DWORD" = 4, "GRANULARITY_ODT_ENTRY_SIZE_DAQ_DLONG" = 8
  };
  uchar; /* MAX_ODT_ENTRY_SIZE_DAQ */
  enum { "NO_OVERLOAD_INDICATION" = 0, "OVERLOAD_INDICATION_PID" = 1, "OVERLOAD_INDICATION_EVENT" = 2 };
  taggedstruct {
    "DAQ_ALTERNATING_SUPPORTED" uint;
    "PRESCALER_SUPPORTED";
    "RESUME_SUPPORTED";
    "STORE_DAQ_SUPPORTED";
    block "STIM" struct {
      enum {
        "GRANULARITY_ODT_ENTRY_SIZE_STIM_BYTE" = 1, "GRANULARITY_ODT_ENTRY_SIZE_STIM_WORD" = 2,
        "GRANULARITY_ODT_ENTRY_SIZE_STIM_DWORD" = 4, "GRANULARITY_ODT_ENTRY_SIZE_STIM_DLONG" = 8
      };
      uchar; /* MAX_ODT_ENTRY_SIZE_STIM */
      taggedstruct {
        "BIT_STIM_SUPPORTED";
        "MIN_ST_STIM" uchar;
      };
    };
    block "TIMESTAMP_SUPPORTED" struct {
      uint; /* TIMESTAMP_TICKS */
      enum { "NO_TIME_STAMP" = 0, "SIZE_BYTE" = 1, "SIZE_WORD" = 2, "SIZE_DWORD" = 4 };
      enum {
        "UNIT_1NS" = 0, "UNIT_10NS" = 1, "UNIT_100NS" = 2, "UNIT_1US" = 3, "UNIT_10US" = 4, "UNIT_100US" = 5,
        "UNIT_1MS" = 6, "UNIT_10MS" = 7, "UNIT_100MS" = 8, "UNIT_1S" = 9, "UNIT_1PS" = 10, "UNIT_10PS" = 11,
        "UNIT_100PS" = 12
      };
      taggedstruct {
        "TIMESTAMP_FIXED";
      };
    };
    "PID_OFF_SUPPORTED";
    (block "DAQ_LIST" struct {
      uint; /* DAQ_LIST_NUMBER */
      taggedstruct {
        "DAQ_LIST_TYPE" enum { "DAQ" = 1, "STIM" = 2, "DAQ_STIM" = 3 };
        "MAX_ODT" uchar;
        "MAX_ODT_ENTRIES" uchar;
        "FIRST_PID" uchar;
        "EVENT_FIXED" uint;
        block "PREDEFINED" taggedstruct {
          (block "ODT" struct {
            uchar; /* ODT number */
            taggedstruct {
              ("ODT_ENTRY" struct {
                uchar; /* ODT_ENTRY number */
                ulong; /* address of element */
                uchar; /* address extension of element */
                uchar; /* size of element [AG] */
                uchar; /* BIT_OFFSET */
              })*;
            };
          })*;
        };
      };
    })*;
    (block "EVENT" struct {
      char[101]; /* EVENT_CHANNEL_NAME */
      char[9]; /* EVENT_CHANNEL_SHORT_NAME */
      uint; /* EVENT_CHANNEL_NUMBER */
      enum { "DAQ" = 1, "STIM" = 2, "DAQ_STIM" = 3 };
      uchar; /* MAX_DAQ_LIST */
      uchar; /* EVENT_CHANNEL_TIME_CYCLE */
      uchar; /* EVENT_CHANNEL_TIME_UNIT */
      uchar; /* EVENT_CHANNEL_PRIORITY */
    })*;
  };
};

taggedunion Daq_Event {
  "FIXED_EVENT_LIST" taggedstruct {
    ("EVENT" uint)*;
  };
  "VARIABLE" taggedstruct {
    block "AVAILABLE_EVENT_LIST" taggedstruct {
      ("EVENT" uint)*;
    };
    block "DEFAULT_EVENT_LIST" taggedstruct {
      ("EVENT" uint)*;
    };
  };
};

struct Pag {
  uchar; /* MAX_SEGMENTS */
  taggedstruct {
    "FREEZE_SUPPORTED";
  };
};

struct Pgm {
  enum { "PGM_MODE_ABSOLUTE" = 1, "PGM_MODE_FUNCTIONAL" = 2, "PGM_MODE_ABSOLUTE_AND_FUNCTIONAL" = 3 };
  uchar; /* MAX_SECTORS */
  uchar; /* MAX_CTO_PGM */
  taggedstruct {
    (block "SECTOR" struct {
      char[101]; /* SECTOR_NAME */
      uchar; /* SECTOR_NUMBER */
      ulong; /* Address */
      ulong; /* Length */
      uchar; /* CLEAR_SEQUENCE_NUMBER */
      uchar; /* PROGRAM_SEQUENCE_NUMBER */
      uchar; /* PROGRAM_METHOD */
    })*;
    "COMMUNICATION_MODE_SUPPORTED" taggedunion {
      "BLOCK" taggedstruct {
        "SLAVE";
        "MASTER" struct {
          uchar; /* MAX_BS_PGM */
          uchar; /* MIN_ST_PGM */
        };
      };
      "INTERLEAVED" uchar; /* QUEUE_SIZE_PGM */
    };
  };
};

struct Segment {
  uchar; /* SEGMENT_NUMBER */
  uchar; /* number of pages */
  uchar; /* ADDRESS_EXTENSION */
  uchar; /* COMPRESSION_METHOD */
  uchar; /* ENCRYPTION_METHOD */
  taggedstruct {
    block "CHECKSUM" struct {
      enum {
        "XCP_ADD_11" = 1, "XCP_ADD_12" = 2, "XCP_ADD_14" = 3, "XCP_ADD_22" = 4, "XCP_ADD_24" = 5,
        "XCP_ADD_44" = 6, "XCP_CRC_16" = 7, "XCP_CRC_16_CITT" = 8, "XCP_CRC_32" = 9, "XCP_USER_DEFINED" = 255
      };
      taggedstruct {
        "MAX_BLOCK_SIZE" ulong;
        "EXTERNAL_FUNCTION" char[256];
      };
    };
    (block "PAGE" struct {
      uchar; /* PAGE_NUMBER */
      enum {
        "ECU_ACCESS_NOT_ALLOWED" = 0, "ECU_ACCESS_WITHOUT_XCP_ONLY" = 1, "ECU_ACCESS_WITH_XCP_ONLY" = 2,
        "ECU_ACCESS_DONT_CARE" = 3
      };
      enum {
        "XCP_READ_ACCESS_NOT_ALLOWED" = 0, "XCP_READ_ACCESS_WITHOUT_ECU_ONLY" = 1,
        "XCP_READ_ACCESS_WITH_ECU_ONLY" = 2, "XCP_READ_ACCESS_DONT_CARE" = 3
      };
      enum {
        "XCP_WRITE_ACCESS_NOT_ALLOWED" = 0, "XCP_WRITE_ACCESS_WITHOUT_ECU_ONLY" = 1,
        "XCP_WRITE_ACCESS_WITH_ECU_ONLY" = 2, "XCP_WRITE_ACCESS_DONT_CARE" = 3
      };
      taggedstruct {
        "INIT_SEGMENT" uchar;
      };
    })*;
    (block "ADDRESS_MAPPING" struct {
      ulong; /* source address */
      ulong; /* destination address */
      ulong; /* length */
    })*;
    "PGM_VERIFY" ulong;
  };
};

taggedstruct Common_Parameters {
  block "PROTOCOL_LAYER" struct Protocol_Layer;
  block "SEGMENT" struct Segment;
  block "DAQ" struct Daq;
  block "PAG" struct Pag;
  block "PGM" struct Pgm;
  block "DAQ_EVENT" taggedunion Daq_Event;
};

struct CAN_Parameters {
  uint; /* XCP on CAN version, e.g. "1.0" = 0x0100 */
  taggedstruct {
    "CAN_ID_BROADCAST" ulong;
    "CAN_ID_MASTER" ulong;
    "CAN_ID_MASTER_INCREMENTAL";
    "CAN_ID_SLAVE" ulong;
    "BAUDRATE" ulong;
    "SAMPLE_POINT" uchar;
    "SAMPLE_RATE" enum { "SINGLE" = 1, "TRIPLE" = 3 };
    "BTL_CYCLES" uchar;
    "SJW" uchar;
    "SYNC_EDGE" enum { "SINGLE" = 1, "DUAL" = 2 };
    "MAX_DLC_REQUIRED";
    (block "DAQ_LIST_CAN_ID" struct {
      uint; /* reference to DAQ_LIST_NUMBER */
      taggedstruct {
        "VARIABLE";
        "FIXED" ulong;
      };
    })*;
  };
};

block "IF_DATA" taggedunion if_data {
  "XCP" struct {
    taggedstruct Common_Parameters;
    taggedstruct {
      block "XCP_ON_CAN" struct {
        struct CAN_Parameters;
        taggedstruct Common_Parameters;
      };
    };
  };
};
"""


def _q(text: str) -> str:
    """An A2L string literal (no newlines; quotes doubled as the standard escapes them)."""
    return '"' + text.replace("\\", "\\\\").replace('"', '""').replace("\n", " ") + '"'


def _num(x: float) -> str:
    """A limit, exactly: a whole number without a decimal point, any other as its shortest round-trip repr."""
    x = float(x)
    return fmt(x, None, missing=repr(x))  # a non-finite limit (the store has none) reads as its repr, as before


def _unit_ident(unit: str) -> str:
    name = re.sub(r"[^A-Za-z0-9]+", "_", unit).strip("_")
    return name or "none"


class _CompuMethods:
    def __init__(self) -> None:
        self.by_unit: dict[str, str] = {}

    def name(self, unit: str) -> str:
        if unit not in self.by_unit:
            base = f"CM_{_unit_ident(unit if unit not in ('', '-') else 'none')}"
            name, k = base, 2
            while name in self.by_unit.values():
                name, k = f"{base}_{k}", k + 1
            self.by_unit[unit] = name
        return self.by_unit[unit]


def a2l_text(memory: MemoryMap, *, daq: DaqConfig | None = None, can_id_master: int = 0x7E0,
             can_id_slave: int = 0x7E1, bitrate_bps: int = 500_000, max_bs: int = 42, min_st_100us: int = 0,
             version: str = "0.1.0", asap2_version: str = DEFAULT_ASAP2_VERSION) -> str:
    if asap2_version not in ASAP2_VERSIONS:
        raise ValueError(f"ASAP2 version {asap2_version!r}: one of {', '.join(ASAP2_VERSIONS)}")
    major, minor = ASAP2_VERSIONS[asap2_version]
    daq = daq or DaqConfig()
    cms = _CompuMethods()
    out = [
        f"ASAP2_VERSION {major} {minor}",
        f"/begin PROJECT {A2L_NAME} {_q('hil4ws: 4WS-4WD HIL rig, controller_svc over XCP on CAN')}",
        f"  /begin HEADER {_q('generated by hil a2l from the controller parameter store and measurement table')}",
        f"    VERSION {_q(version)}",
        "  /end HEADER",
        f"  /begin MODULE controller_svc {_q('coordinated 4WS-4WD controller')}",
        "    /begin A2ML",
        XCP_A2ML.strip("\n"),
        "    /end A2ML",
        *_mod_par(memory, version),
        *_MOD_COMMON,
        *_if_data_xcp(daq, can_id_master, can_id_slave, bitrate_bps, max_bs, min_st_100us),
        *_objects(memory, cms),
        *_groups(memory),
        "  /end MODULE",
        "/end PROJECT",
    ]
    return "\n".join(out) + "\n"


def _mod_par(memory: MemoryMap, version: str) -> list[str]:
    cal, meas = memory.cal_segment, memory.meas_segment
    return [
        f"    /begin MOD_PAR {_q('XCP memory map of controller_svc')}",
        f"      VERSION {_q(version)}",
        f"      ADDR_EPK 0x{memory.epk_address:X}",
        f"      EPK {_q(memory.epk)}",
        "      /begin MEMORY_SEGMENT CAL_PARAMS "
        f"{_q('calibration parameters: page 0 working (RAM), page 1 reference')}",
        f"        DATA FLASH INTERN 0x{cal.base:X} 0x{cal.size:X} -1 -1 -1 -1 -1",
        "        /begin IF_DATA XCP",
        "          /begin SEGMENT 0 2 0 0 0",
        "            /begin CHECKSUM XCP_CRC_32 MAX_BLOCK_SIZE 0x10000 /end CHECKSUM",
        "            /begin PAGE 0 ECU_ACCESS_DONT_CARE XCP_READ_ACCESS_DONT_CARE XCP_WRITE_ACCESS_DONT_CARE "
        "/end PAGE",
        "            /begin PAGE 1 ECU_ACCESS_DONT_CARE XCP_READ_ACCESS_DONT_CARE XCP_WRITE_ACCESS_NOT_ALLOWED "
        "/end PAGE",
        "          /end SEGMENT",
        "        /end IF_DATA",
        "      /end MEMORY_SEGMENT",
        f"      /begin MEMORY_SEGMENT MEAS_SIGNALS {_q('measurement signals of the last cycle (read-only)')}",
        f"        VARIABLES RAM INTERN 0x{meas.base:X} 0x{meas.size:X} -1 -1 -1 -1 -1",
        "      /end MEMORY_SEGMENT",
        "    /end MOD_PAR",
    ]


_MOD_COMMON = (
    f"    /begin MOD_COMMON {_q('Intel byte order, byte alignment')}",
    "      BYTE_ORDER MSB_LAST",
    "      ALIGNMENT_BYTE 1",
    "      ALIGNMENT_WORD 1",
    "      ALIGNMENT_LONG 1",
    "      ALIGNMENT_FLOAT32_IEEE 1",
    "      ALIGNMENT_FLOAT64_IEEE 1",
    "    /end MOD_COMMON",
)


def _if_data_xcp(daq: DaqConfig, can_id_master: int, can_id_slave: int, bitrate_bps: int, max_bs: int,
                 min_st_100us: int) -> list[str]:
    return [
        "    /begin IF_DATA XCP",
        f"      /begin PROTOCOL_LAYER 0x0100 2000 2000 2000 2000 2000 2000 2000 {MAX_CTO} {MAX_DTO} "
        "BYTE_ORDER_MSB_LAST ADDRESS_GRANULARITY_BYTE",
        *(f"        OPTIONAL_CMD {cmd.name}" for cmd in OPTIONAL_COMMANDS),
        f"        COMMUNICATION_MODE_SUPPORTED BLOCK MASTER {max_bs} {min_st_100us}",
        "      /end PROTOCOL_LAYER",
        f"      /begin DAQ DYNAMIC {daq.max_daq} 1 0 OPTIMISATION_TYPE_DEFAULT ADDRESS_EXTENSION_FREE "
        f"IDENTIFICATION_FIELD_TYPE_ABSOLUTE GRANULARITY_ODT_ENTRY_SIZE_DAQ_BYTE {daq.max_entry_size} "
        "NO_OVERLOAD_INDICATION",
        "        PRESCALER_SUPPORTED",
        "        /* DAQ clock: in real time the controller's monotonic clock from its start, each sample stamped at",
        "           the end of its cycle; in lockstep and batch runs the simulated time, cycle x 10 ms */",
        f"        /begin TIMESTAMP_SUPPORTED 0x{daq.timestamp_ticks:X} {_TIMESTAMP_SIZE[daq.timestamp_size]} "
        f"{_TIMESTAMP_UNIT[daq.timestamp_unit]} /end TIMESTAMP_SUPPORTED",
        f"        /begin EVENT {_q(EVENT_NAME)} {_q(EVENT_SHORT_NAME)} 0 DAQ 0xFF {daq.event_time_cycle} "
        f"{daq.event_time_unit} 0 /end EVENT",
        "      /end DAQ",
        "      /begin PAG 1 /end PAG",
        "      /begin XCP_ON_CAN 0x0100",
        f"        CAN_ID_MASTER 0x{can_id_master:X}",
        f"        CAN_ID_SLAVE 0x{can_id_slave:X}",
        f"        BAUDRATE {bitrate_bps}",
        "      /end XCP_ON_CAN",
        "    /end IF_DATA",
    ]


def _objects(memory: MemoryMap, cms: _CompuMethods) -> list[str]:
    """CHARACTERISTICs, MEASUREMENTs, then the COMPU_METHODs their units asked for and the RECORD_LAYOUTs."""
    out: list[str] = []
    for e in memory.cal:
        out += [f"    /begin CHARACTERISTIC {e.name} {_q(e.description)}",
                f"      VALUE 0x{e.address:X} {_RECORD_LAYOUT[e.type]} 0 {cms.name(e.unit)} {_num(e.lower)} "
                f"{_num(e.upper)}",
                f"      PHYS_UNIT {_q(e.unit)}",
                "    /end CHARACTERISTIC"]
    for e in memory.meas:
        out += [f"    /begin MEASUREMENT {e.name} {_q(e.description)}",
                f"      {_A2L_TYPE[e.type]} {cms.name(e.unit)} 0 0 {_num(e.lower)} {_num(e.upper)}",
                f"      ECU_ADDRESS 0x{e.address:X}",
                f"      PHYS_UNIT {_q(e.unit)}",
                "      /begin IF_DATA XCP",
                "        /begin DAQ_EVENT FIXED_EVENT_LIST EVENT 0 /end DAQ_EVENT",
                "      /end IF_DATA",
                "    /end MEASUREMENT"]
    for unit, name in cms.by_unit.items():
        out += [f"    /begin COMPU_METHOD {name} {_q(f'unit {unit}' if unit else 'no unit')} IDENTICAL \"%12.6\" "
                f"{_q(unit)}",
                "    /end COMPU_METHOD"]
    for kind in ("f32", "i32", "u32"):
        out += [f"    /begin RECORD_LAYOUT {_RECORD_LAYOUT[kind]}",
                f"      FNC_VALUES 1 {_A2L_TYPE[kind]} COLUMN_DIR DIRECT",
                "    /end RECORD_LAYOUT"]
    return out


def _groups(memory: MemoryMap) -> list[str]:
    """One GROUP per controller block: its parameters and its signals."""
    groups: dict[str, tuple[list[str], list[str]]] = {}
    for e in memory.cal:
        groups.setdefault(e.block, ([], []))[0].append(e.name)
    for e in memory.meas:
        groups.setdefault(e.group, ([], []))[1].append(e.name)
    out: list[str] = []
    for group, (chars, meass) in groups.items():
        out += [f"    /begin GROUP {group} {_q(GROUP_TITLES.get(group, group))}", "      ROOT"]
        for kind, names in (("REF_CHARACTERISTIC", chars), ("REF_MEASUREMENT", meass)):
            if names:
                out += [f"      /begin {kind}", *(f"        {n}" for n in names), f"      /end {kind}"]
        out.append("    /end GROUP")
    return out
