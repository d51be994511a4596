"""Codec benchmark: us per encode+decode of each cyclic frame, beside cantools.

Both sides take the same dict of physical values (every signal) and give back
a dict of physical values; both are timed in the same run, interleaved, best of
``--repeat`` rounds.  The E2E cost (protect + receiver check) is timed apart.

    python bench/bench_codec.py [--number 2000] [--repeat 25] [--check]
"""

from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path
from typing import Callable, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from rig.protocol import DEVICES, E2EReceiver, load_protocol, protect  # noqa: E402

GOAL_US, GOAL_RATIO = 3.0, 5.0


def _mid_values(codec) -> dict[str, float]:
    """A dict of every signal at 40 % of its range (all signals: cantools needs them)."""
    values = {}
    for name, (lo, hi) in codec.ranges.items():
        x = lo + 0.4 * (hi - lo)
        values[name] = round(x) if (hi - lo) <= 255 and float(lo).is_integer() else x
    return codec.decode(codec.encode(values, counter=3))


def _best_us(fn: Callable[[], object], number: int, repeat: int) -> list[float]:
    return [t / number * 1e6 for t in timeit.repeat(fn, number=number, repeat=repeat)]


def bench_frame(codec, message, number: int, repeat: int) -> tuple[float, float, float]:
    """(ours us, cantools us, e2e us) per frame, best of ``repeat`` interleaved rounds."""
    values = _mid_values(codec)
    data = codec.encode(values)
    encode, decode = codec.encode, codec.decode
    c_encode, c_decode = message.encode, message.decode
    fid = codec.frame_id
    rx = E2EReceiver()
    counter = [0]

    def ours() -> None:
        decode(encode(values, counter=3))

    def theirs() -> None:
        c_decode(c_encode(values), decode_choices=False)

    def e2e() -> None:
        k = counter[0] = counter[0] + 1
        rx.check(fid, protect(fid, data, k))

    assert c_encode(values) == data and abs(c_decode(data, decode_choices=False)["CRC"]
                                            - decode(data)["CRC"]) == 0
    best = [float("inf")] * 3
    slow = max(1, number // 5)  # cantools is slower: fewer calls per round, same wall time
    for _ in range(repeat):
        for i, (fn, n) in enumerate(((ours, number), (theirs, slow), (e2e, number))):
            best[i] = min(best[i], *_best_us(fn, n, 1))
    return best[0], best[1], best[2]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=2000, help="calls per round (ours)")
    parser.add_argument("--repeat", type=int, default=25, help="rounds; the best is reported")
    parser.add_argument("--check", action="store_true",
                        help=f"exit 1 unless every frame is <= {GOAL_US} us and >= {GOAL_RATIO}x")
    args = parser.parse_args(argv)
    if args.number < 1 or args.repeat < 1:
        parser.error("--number and --repeat must be at least 1")
    head = (f"{'frame':<14}{'id':>6}{'bytes':>6}{'ours us':>9}{'cantools us':>13}{'ratio':>8}"
            f"{'e2e us':>9}")
    print("encode+decode per frame (dict of physical values in and out), best of "
          f"{args.repeat} rounds; e2e = protect + receiver check")
    print(head)
    print("-" * len(head))
    ok = True
    for device in DEVICES:
        proto = load_protocol(device)
        for codec in proto.cyclic:
            message = proto.database.get_message_by_frame_id(codec.frame_id)
            ours, theirs, e2e_us = bench_frame(codec, message, args.number, args.repeat)
            ratio = theirs / ours
            ok &= ours <= GOAL_US and ratio >= GOAL_RATIO
            print(f"{codec.name:<14}{codec.frame_id:>#6x}{codec.length:>6}{ours:>9.2f}"
                  f"{theirs:>13.2f}{ratio:>7.1f}x{e2e_us:>9.2f}")
    print(f"goal: <= {GOAL_US} us and >= {GOAL_RATIO}x cantools per frame: "
          f"{'met' if ok else 'NOT met'}")
    return 0 if ok or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())
