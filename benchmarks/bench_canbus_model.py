"""Cost of the bit-timed bus model per frame: frame_length_bits and TimedBus
carrying a contract-like load (a plant and a controller node, 7 + 4 eight-byte frames every 10 ms with
changing data, and a listener), driven as a broker drives it: advance to now, submit, advance.

    python benchmarks/bench_canbus_model.py [--seconds S] [--repeats N]
"""

import argparse
import random
import statistics
import time

from hil.core.canbus import TimedBus
from hil.core.canframe import Frame, frame_length_bits


def median_us(fn, n: int, repeats: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated bus time per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    args = parser.parse_args()

    rng = random.Random(1)
    fresh = [Frame(rng.randrange(0x800), dlc=8, data=rng.randbytes(8)) for _ in range(20_000)]
    fresh_us = median_us(lambda: [frame_length_bits(f) for f in fresh], len(fresh), args.repeats)
    print(f"frame_length_bits:               {fresh_us:.2f} us (once per frame queued)")

    cycles = int(args.seconds * 100)
    plant_ids, ctrl_ids = range(0x100, 0x107), range(0x200, 0x204)

    def carry() -> None:
        bus = TimedBus(500_000)
        plant, ctrl, _ = bus.add_node("plant"), bus.add_node("controller"), bus.add_node("recorder")
        delivered = 0
        for k in range(cycles):
            now = k * 10_000_000
            delivered += len(bus.advance(now))
            for i in plant_ids:
                bus.submit(plant, Frame(i, dlc=8, data=rng.randbytes(8)), now)
            answer = now + 1_500_000
            delivered += len(bus.advance(answer))
            for i in ctrl_ids:
                bus.submit(ctrl, Frame(i, dlc=8, data=rng.randbytes(8)), answer)
            while (t := bus.next_event_ns()) is not None and t < now + 10_000_000:
                delivered += len(bus.advance(t))
        if delivered < cycles * 11 * 3:
            raise AssertionError(f"only {delivered} events")

    n = cycles * 11
    per_frame = median_us(carry, n, args.repeats)
    print(f"TimedBus, contract-like load:    {per_frame:.2f} us per frame (3 nodes; building frames, events)")
    print(f"  = {per_frame * 1100 / 10_000:.2f} % of one core at 1100 frames/s")


if __name__ == "__main__":
    main()
