"""The batch-order protocol (hil.orders): one reply line per order, errors answered and survived."""

import io
import json
import threading

import pytest

from hil.orders import ArgvParser, argv_of, serve_orders


def replies(lines, handle, stop=None):
    out = io.StringIO()
    serve_orders(handle, lines=lines, out=out, stop=stop)
    return [json.loads(x) for x in out.getvalue().splitlines()]


def test_each_order_gets_one_reply_with_its_id_and_failures_do_not_stop_the_service():
    seen = []

    def handle(order):
        seen.append(order["id"])
        if order.get("boom"):
            raise KeyError("boom")
        return {"ok": order["x"] * 2}

    got = replies(['{"id": 1, "x": 2}\n', "\n", "not json\n", "[1]\n", '{"id": "b", "boom": true}\n',
                   '{"id": 3}\n', '{"id": 4, "x": 5}\n'], handle)
    assert got[0] == {"id": 1, "ok": 4}
    assert got[1]["id"] is None and got[1]["error"].startswith("JSONDecodeError")
    assert got[2] == {"id": None, "error": "ValueError: an order is a JSON object"}
    assert got[3]["id"] == "b" and "KeyError" in got[3]["error"]
    assert got[4]["id"] == 3 and "KeyError" in got[4]["error"]
    assert got[5] == {"id": 4, "ok": 10}
    assert seen == [1, "b", 3, 4]


def test_a_set_stop_event_ends_the_loop_before_the_next_order():
    stop = threading.Event()

    def handle(order):
        stop.set()
        return {}

    assert replies(['{"id": 1}\n', '{"id": 2}\n'], handle, stop) == [{"id": 1}]


def test_order_arguments_are_parsed_without_exiting():
    p = ArgvParser("run")
    p.add_argument("--speed", type=float)
    assert p.parse_args(argv_of({"run": ["--speed", "50"]}, "run")).speed == 50.0
    with pytest.raises(ValueError, match="invalid float"):
        p.parse_args(["--speed", "fast"])
    with pytest.raises(ValueError, match="unrecognized"):
        p.parse_args(["--nope"])
    with pytest.raises(ValueError, match="list of argument strings"):
        argv_of({"run": "--speed 50"}, "run")
