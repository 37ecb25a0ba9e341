"""Calibration plane end to end over Zenoh, with a real ParameterStore committed by a 10 ms "controller" thread."""

import json
import threading

import pytest

from controller_svc.calibration import CalibrationClient, CalibrationError, CalibrationServer, CalibrationTimeout
from controller_svc.params.store import ParameterStore, parameter_specs
from tests.conftest import scaled

LAMBDA = "smc.reaching_gain_lambda_1ps"


class Committer:
    """Stands in for the controller loop: commit at each 10 ms cycle boundary, then notify."""

    def __init__(self, store, notifier):
        self.store, self.notifier = store, notifier
        self.stop = threading.Event()
        self.versions_at_commit = []
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        while not self.stop.wait(0.01):
            res = self.store.commit()
            if res.applied:
                self.versions_at_commit.append((res.version, dict(self.store.values())))
            self.notifier.notify(res)


def _wait_for_server(client, limit_s=10.0):
    """A query sent before the queryable's declaration has reached this peer finds no server; retry."""
    import time

    deadline = time.monotonic() + scaled(limit_s)
    while True:
        try:
            return client.list()
        except CalibrationTimeout:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


@pytest.fixture
def plane(zpair):
    from controller_svc.calibration import CommitNotifier

    a, b = zpair
    store = ParameterStore()
    notifier = CommitNotifier()
    server = CalibrationServer(a, store, notifier=notifier, commit_timeout_s=1.0)
    committer = Committer(store, notifier)
    committer.thread.start()
    client = CalibrationClient(b, timeout_s=3.0)
    _wait_for_server(client)
    yield store, client, committer, server
    committer.stop.set()
    committer.thread.join(2)
    server.close()


@pytest.fixture(autouse=True)
def _link_up(zpair):
    import time

    time.sleep(0.3)


def test_set_replies_after_the_commit_with_the_applied_value_and_version(plane):
    store, client, committer, _ = plane
    v0 = store.version
    reply = client.set(LAMBDA, 12.5)
    assert reply.applied == {LAMBDA: 12.5}
    assert reply.changed == [LAMBDA]
    assert reply.version == (v0 + 1) & 0xFFFF
    # the reply's version is one the controller committed, and that commit already held the value
    committed = dict(committer.versions_at_commit)
    assert reply.version in committed and committed[reply.version][LAMBDA] == 12.5
    assert store.snapshot().smc.reaching_gain_lambda_1ps == 12.5
    assert store.staged() == {}
    assert client.get(LAMBDA) == 12.5


@pytest.mark.parametrize("name, value, needle", [
    (LAMBDA, 150.0, r"out of range \[0.0, 99.0\] 1/s"),
    (LAMBDA, -1.0, "out of range"),
    (LAMBDA, float("nan"), "not finite"),
    ("smc.no_such_gain", 1.0, "unknown parameter"),
    ("mpc.prediction_horizon", 20.5, "not an integer"),
])
def test_invalid_set_is_refused_and_changes_nothing(plane, name, value, needle):
    store, client, _, _ = plane
    before, v0 = store.values(), store.version
    with pytest.raises(CalibrationError, match=needle):
        client.set(name, value)
    assert store.values() == before and store.version == v0 and store.staged() == {}


def test_a_batch_with_one_bad_value_stages_nothing(plane):
    store, client, _, _ = plane
    before = store.values()
    with pytest.raises(CalibrationError, match="out of range"):
        client.set_many({"smc.sample_time_s": 0.01, LAMBDA: 1000.0})
    assert store.values() == before and store.staged() == {}


def test_a_commit_refused_by_a_cross_field_rule_is_reported(plane):
    store, client, _, _ = plane
    before = store.values()
    with pytest.raises(CalibrationError, match=r"commit refused.*transition_start_speed_mps"):
        client.set("steering_ratio.transition_start_speed_mps", 30.0)  # above the end speed (25)
    assert store.values() == before


def test_set_without_a_running_controller_times_out_clearly(zpair):
    a, b = zpair
    store = ParameterStore()
    from controller_svc.calibration import CommitNotifier

    server = CalibrationServer(a, store, notifier=CommitNotifier(), commit_timeout_s=0.3)
    try:
        client = CalibrationClient(b, timeout_s=3.0)
        _wait_for_server(client)
        with pytest.raises(CalibrationError, match="no controller commit"):
            client.set(LAMBDA, 20.0)
        assert store.get(LAMBDA) == 10.0  # staged, not running
    finally:
        server.close()


def test_list_carries_all_metadata(plane):
    store, client, _, _ = plane
    listing = client.list()
    specs = parameter_specs()
    assert [i.name for i in listing.params] == [s.name for s in specs]
    lam = next(i for i in listing.params if i.name == LAMBDA)
    spec = store.spec(LAMBDA)
    assert (lam.unit, lam.min, lam.max, lam.step, lam.default, lam.block, lam.index, lam.description) == (
        spec.unit, spec.min, spec.max, spec.step, spec.default, spec.block, spec.index, spec.description)
    assert lam.working == lam.reference == 10.0


def test_get_pages_and_unknown_names(plane):
    _store, client, _, _ = plane
    client.set(LAMBDA, 20.0)
    assert client.get(LAMBDA, page="working") == 20.0
    assert client.get(LAMBDA, page="reference") == 10.0
    assert len(client.get_many().values) == len(parameter_specs())
    with pytest.raises(CalibrationError, match="unknown parameter"):
        client.get("nope.nothing")
    with pytest.raises(CalibrationError, match="unknown page"):
        client.get(LAMBDA, page="flash")


def test_page_operations(plane):
    store, client, _, _ = plane
    client.set_many({LAMBDA: 20.0, "smc.sample_time_s": 0.02})
    assert client.diff() == {LAMBDA: (20.0, 10.0), "smc.sample_time_s": (0.02, 0.01)}
    reply = client.revert([LAMBDA])
    assert reply.diff == {"smc.sample_time_s": (0.02, 0.01)} and store.get(LAMBDA) == 10.0
    client.set(LAMBDA, 30.0)
    client.copy_working_to_reference()
    assert client.diff() == {}
    assert store.get(LAMBDA, "reference") == 30.0
    client.set(LAMBDA, 40.0)
    client.revert()  # all
    assert store.get(LAMBDA) == 30.0
    client.set(LAMBDA, 45.0)
    reply = client.copy_reference_to_working()
    assert reply.diff == {} and store.get(LAMBDA) == 30.0


def test_save_and_load(plane, tmp_path):
    store, client, _, _ = plane
    client.set(LAMBDA, 33.0)
    path = tmp_path / "set.json"
    reply = client.save(path)
    assert reply.count == len(parameter_specs())
    assert json.loads(path.read_text())["parameters"][LAMBDA] == 33.0
    client.set(LAMBDA, 5.0)
    reply = client.load(path)
    assert store.get(LAMBDA) == 33.0 and reply.version == store.version
    # a bad file changes nothing
    doc = json.loads(path.read_text())
    doc["parameters"][LAMBDA] = 500.0
    doc["parameters"]["smc.sample_time_s"] = 0.02
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    before = store.values()
    with pytest.raises(CalibrationError, match="out of range"):
        client.load(bad)
    with pytest.raises(CalibrationError, match="cannot read"):
        client.load(tmp_path / "missing.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="cannot read"):
        client.load(tmp_path / "junk.json")
    assert store.values() == before and store.staged() == {}


def test_save_and_load_a_dcm_parameter_set(plane, tmp_path):
    """The plane (and so the dashboard's Save/Load set) writes and reads ASAM DCM when the file ends in .dcm,
    parsed here by the same DCM reader `hil dcm import` uses, with a bad entry changing nothing."""
    from controller_svc.xcp.core.dcm import parse_dcm

    store, client, _, _ = plane
    client.set(LAMBDA, 33.0)
    path = tmp_path / "set.dcm"
    assert client.save(path).count == len(parameter_specs())
    text = path.read_text()
    assert text.count("FESTWERT ") == len(parameter_specs()) and "KONSERVIERUNG_FORMAT" in text
    assert parse_dcm(text) == store.values()
    client.set(LAMBDA, 5.0)
    reply = client.load(path)
    assert store.get(LAMBDA) == 33.0 and reply.version == store.version
    bad = tmp_path / "bad.dcm"
    bad.write_text(text.replace("FESTWERT " + LAMBDA, "FESTWERT no.such.param"))
    before = store.values()
    with pytest.raises(CalibrationError, match=r"no\.such\.param"):
        client.load(bad)
    assert store.values() == before


def test_param_dir_confines_files(zpair, tmp_path):
    a, b = zpair
    from controller_svc.calibration import CommitNotifier

    server = CalibrationServer(a, ParameterStore(), notifier=CommitNotifier(), param_dir=tmp_path)
    try:
        client = CalibrationClient(b)
        _wait_for_server(client)
        assert client.save("inside.json").path == str(tmp_path / "inside.json")
        with pytest.raises(CalibrationError, match="outside the parameter directory"):
            client.save("../escape.json")
    finally:
        server.close()


def test_no_server_gives_a_timeout(zpair):
    _, b = zpair
    with pytest.raises(CalibrationTimeout, match="no reply"):
        CalibrationClient(b, timeout_s=0.3).list()


def test_malformed_request_gets_an_error_reply(zpair, plane):
    _, b = zpair
    replies = list(b.get("hil/controller/calib/set", payload=b"\x93\x01", timeout=3))
    assert replies and replies[0].err is not None
    assert b"CalibSetRequest" in replies[0].err.payload.to_bytes()
