"""Codec benchmark: us per encode+decode of each cyclic frame, beside cantools.

Both sides take the same dict of physical values (every signal) and give back
a dict of physical values; both are timed in the same run, interleaved: the
best of ``--repeat`` rounds for the times, the median of the rounds' own ratios
for the ratio.  The E2E cost (protect + receiver check) is timed apart.

    python bench/bench_codec.py [--number 500] [--repeat 60] [--check]
"""

from __future__ import annotations

import argparse
import statistics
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


def _us(fn: Callable[[], object], number: int) -> float:
    return timeit.timeit(fn, number=number) / number * 1e6


def bench_frame(codec, message, number: int, repeat: int) -> tuple[float, float, float, float]:
    """(ours us, cantools us, ratio, e2e us) per frame.

    Each round times ours, cantools and E2E back to back; the times are the best
    round's, the ratio the median of the rounds' own ratios (so that a burst of
    steal time on this shared machine hits both sides of a ratio alike).
    """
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

    if c_encode(values) != data or c_decode(data, decode_choices=False).keys() != decode(data).keys():
        raise AssertionError(f"{codec.name}: ours and cantools disagree on {values}")
    slow = max(1, number // 5)  # cantools is slower: fewer calls, about the same time
    rounds = [(_us(ours, number), _us(theirs, slow), _us(e2e, number)) for _ in range(repeat)]
    ratio = statistics.median(t / o for o, t, _ in rounds)
    return (min(r[0] for r in rounds), min(r[1] for r in rounds), ratio,
            min(r[2] for r in rounds))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=500, help="calls per round (ours)")
    parser.add_argument("--repeat", type=int, default=60, help="rounds: best time, median ratio")
    parser.add_argument("--check", action="store_true",
                        help=f"exit 1 unless every frame is <= {GOAL_US} us and >= {GOAL_RATIO}x")
    args = parser.parse_args(argv)
    if args.number < 1 or args.repeat < 1:
        parser.error("--number and --repeat must be at least 1")
    head = (f"{'frame':<14}{'id':>6}{'bytes':>6}{'ours us':>9}{'cantools us':>13}{'ratio':>8}"
            f"{'e2e us':>9}")
    print(f"encode+decode per frame (dict of physical values in and out), best of {args.repeat}"
          " rounds; ratio = median per round; e2e = protect + receiver check")
    print(head)
    print("-" * len(head))
    ok = True
    for device in DEVICES:
        proto = load_protocol(device)
        for codec in proto.cyclic:
            message = proto.database.get_message_by_frame_id(codec.frame_id)
            ours, theirs, ratio, e2e_us = bench_frame(codec, message, args.number, args.repeat)
            ok &= ours <= GOAL_US and ratio >= GOAL_RATIO
            print(f"{codec.name:<14}{codec.frame_id:>#6x}{codec.length:>6}{ours:>9.2f}"
                  f"{theirs:>13.2f}{ratio:>7.1f}x{e2e_us:>9.2f}")
    print(f"goal: <= {GOAL_US} us and >= {GOAL_RATIO}x cantools per frame: "
          f"{'met' if ok else 'NOT met'}")
    return 0 if ok or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())
