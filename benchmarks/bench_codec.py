"""Codec benchmark: our encode (E2E counter + CRC, strict) + validating decode, per frame, against cantools'
own strict encode + decode of the same frames in the same run.

    python benchmarks/bench_codec.py [--rounds N]
"""

import argparse
import statistics
import time

from hil.contract import load_codec
from hil.core.codec import RxMonitor, RxStatus


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2000, help="passes over the 11 cyclic messages")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    args = parser.parse_args()

    codec = load_codec()
    specs = [s for s in codec.specs.values() if s.protected]
    frames = {s.name: {sig.name: (sig.minimum + sig.maximum) / 2 for sig in s.signals} for s in specs}
    raw_msgs = {s.name: codec.db.get_message_by_name(s.name) for s in specs}
    raw_frames = {n: {**v, f"{n}_CRC": 0, f"{n}_COUNTER": 3} for n, v in frames.items()}

    def ours() -> None:
        rx = RxMonitor(codec)
        t = 0
        for _ in range(args.rounds):
            for name, values in frames.items():
                fid, data = codec.encode(name, values)
                if rx.feed(fid, data, t).status is not RxStatus.OK:
                    raise AssertionError("decode failed")
            t += 10_000_000

    def cantools_raw() -> None:
        for _ in range(args.rounds):
            for name, values in raw_frames.items():
                msg = raw_msgs[name]
                msg.decode(msg.encode(values, strict=True), decode_choices=False)

    n = args.rounds * len(specs)
    results = {}
    for label, fn in (("ours", ours), ("cantools", cantools_raw)):
        fn()  # warm up
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) / n * 1e6)
        results[label] = statistics.median(times)
    print(f"frames per repeat: {n}")
    print(f"ours     encode+CRC+validate+decode: {results['ours']:.2f} us/frame")
    print(f"cantools strict encode+decode:        {results['cantools']:.2f} us/frame (reference, same run)")
    print(f"ratio ours/cantools: {results['ours'] / results['cantools']:.2f}")
    per_cycle_ms = results["ours"] * len(specs) / 1000
    print(f"full 11-frame cycle: {per_cycle_ms:.3f} ms of CPU per 10 ms ({per_cycle_ms / 10 * 100:.1f} %)")


if __name__ == "__main__":
    main()
