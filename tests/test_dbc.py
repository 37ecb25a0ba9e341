"""The DBC contract: loads cleanly, is complete, and its ranges and priorities make sense."""

import math
import subprocess
import sys
import warnings

import cantools

from dbc import VEHICLE_DBC
from hil.contract import load_codec

PLANT_TO_CONTROLLER = {
    "VEH_MOTION_1": {"VehSpeed", "LongAccel", "LatAccel"},
    "VEH_MOTION_2": {"YawRate", "Sideslip", "RoadMuEst"},
    "DRIVER_INPUT": {"SteerWheelAngle", "SteerWheelRate", "AccelReq", "SteerModeReq"},
    "WHEEL_SPEEDS": {"WhlSpd_FL", "WhlSpd_FR", "WhlSpd_RL", "WhlSpd_RR"},
    "STEER_FB": {"StrAct_FL", "StrAct_FR", "StrAct_RL", "StrAct_RR"},
    "TORQUE_FB": {"TrqAct_FL", "TrqAct_FR", "TrqAct_RL", "TrqAct_RR"},
    "PLANT_STATUS": {"PlantMode", "PlantFlags", "CycleCounter"},
}
CONTROLLER_TO_PLANT = {
    "STEER_CMD": {"StrCmd_FL", "StrCmd_FR", "StrCmd_RL", "StrCmd_RR"},
    "TORQUE_CMD": {"TrqCmd_FL", "TrqCmd_FR", "TrqCmd_RL", "TrqCmd_RR"},
    "CTRL_STATUS": {"Strategy", "CtrlMode", "FaultFlags", "ParamVersion", "CycleEcho"},
    "CTRL_COORD": {"Eta4WD", "EtaFWS", "EtaRWS", "ComputeTime"},
}


def test_loads_strictly_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        db = cantools.database.load_file(str(VEHICLE_DBC), strict=True)
    assert len(db.messages) == 13


def test_cantools_dump_is_clean():
    proc = subprocess.run([sys.executable, "-m", "cantools", "dump", str(VEHICLE_DBC)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "warning" not in (proc.stdout + proc.stderr).lower()
    for name in [*PLANT_TO_CONTROLLER, *CONTROLLER_TO_PLANT]:
        assert f"Name:           {name}" in proc.stdout


def test_message_set_is_complete_with_senders_and_receivers():
    codec = load_codec()
    for direction, sender, receiver in ((PLANT_TO_CONTROLLER, "PLANT", "CONTROLLER"),
                                        (CONTROLLER_TO_PLANT, "CONTROLLER", "PLANT")):
        for name, signals in direction.items():
            msg = codec.db.get_message_by_name(name)
            assert msg.senders == [sender]
            assert msg.length == 8 and not msg.is_extended_frame and not msg.is_fd
            assert msg.cycle_time == 10
            assert signals <= {s.name for s in msg.signals}
            for sig in msg.signals:
                assert sig.receivers == [receiver], sig.name


def test_every_cyclic_frame_is_e2e_protected_with_unique_data_ids():
    codec = load_codec()
    protected = [s for s in codec.specs.values() if s.protected]
    assert {s.name for s in protected} == set(PLANT_TO_CONTROLLER) | set(CONTROLLER_TO_PLANT)
    ids = [s.data_id for s in protected]
    assert len(set(ids)) == len(ids) and all(0 < i < 0x10000 for i in ids)
    for spec in protected:
        msg = codec.db.get_message_by_name(spec.name)
        crc = msg.get_signal_by_name(spec.crc_signal)
        counter = msg.get_signal_by_name(spec.counter_signal)
        assert (crc.start, crc.length) == (0, 8)
        assert (counter.start, counter.length) == (8, 4)


def test_physical_limits_match_the_actuators():
    codec = load_codec()
    for corner in ("FL", "FR"):
        for msg, sig in (("STEER_CMD", f"StrCmd_{corner}"), ("STEER_FB", f"StrAct_{corner}")):
            s = codec.spec(msg).signal(sig)
            assert (s.minimum, s.maximum, s.unit) == (-30, 30, "deg")
    for corner in ("RL", "RR"):
        for msg, sig in (("STEER_CMD", f"StrCmd_{corner}"), ("STEER_FB", f"StrAct_{corner}")):
            s = codec.spec(msg).signal(sig)
            assert (s.minimum, s.maximum) == (-6, 6)
    for corner in ("FL", "FR", "RL", "RR"):
        s = codec.spec("TORQUE_CMD").signal(f"TrqCmd_{corner}")
        assert (s.minimum, s.maximum, s.unit) == (-1000, 1000, "Nm")


def test_resolutions_are_fine_enough_for_control():
    """Quantisation well below sensor noise (Table 3, variances) and actuator needs."""
    codec = load_codec()
    sigma_beta_deg = math.sqrt(0.035)
    sigma_yaw_degps = math.sqrt(0.37)
    sigma_ay_mps2 = math.sqrt(0.022) * 9.81
    assert codec.spec("VEH_MOTION_2").signal("Sideslip").resolution <= sigma_beta_deg / 10
    assert codec.spec("VEH_MOTION_2").signal("YawRate").resolution <= sigma_yaw_degps / 10
    assert codec.spec("VEH_MOTION_1").signal("LatAccel").resolution <= sigma_ay_mps2 / 10
    assert codec.spec("STEER_CMD").signal("StrCmd_RL").resolution <= 0.01
    assert codec.spec("TORQUE_CMD").signal("TrqCmd_FL").resolution <= 0.5
    assert codec.spec("VEH_MOTION_1").signal("VehSpeed").resolution <= 0.01
    assert codec.spec("DRIVER_INPUT").signal("SteerWheelAngle").resolution <= 0.1


def test_arbitration_priority_commands_then_sensors_then_status_then_xcp():
    codec = load_codec()
    fid = {n: s.frame_id for n, s in codec.specs.items()}
    commands = [fid["STEER_CMD"], fid["TORQUE_CMD"]]
    sensors = [fid[n] for n in PLANT_TO_CONTROLLER if n != "PLANT_STATUS"]
    assert max(commands) < min(fid["CTRL_COORD"], fid["CTRL_STATUS"]) < min(sensors)
    assert max(sensors) < fid["PLANT_STATUS"] < fid["XCP_CMD"] < fid["XCP_RES"]
    assert (fid["XCP_CMD"], fid["XCP_RES"]) == (0x7E0, 0x7E1)
    # Each side's end-of-cycle frame has its highest ID, so sending in ID order sends it last.
    assert codec.sent_by("PLANT")[-1].name == "PLANT_STATUS"
    assert codec.sent_by("CONTROLLER")[-1].name == "CTRL_STATUS"


def test_the_per_wheel_signal_names_both_nodes_use_are_the_contract_s():
    from hil.contract import load_database
    from hil.core import signals

    db = load_database()
    for message, names in (("WHEEL_SPEEDS", signals.WHEEL_SPEED), ("STEER_FB", signals.STEER_ACTUAL),
                           ("TORQUE_FB", signals.TORQUE_ACTUAL), ("STEER_CMD", signals.STEER_CMD),
                           ("TORQUE_CMD", signals.TORQUE_CMD)):
        in_dbc = {s.name for s in db.get_message_by_name(message).signals}
        assert set(names) <= in_dbc, message
        assert [n.rsplit("_", 1)[1] for n in names] == list(signals.WHEELS)
