"""Prints one JSON line per CoT delivered to the actor of a running constellation.

    python python/examples/cot_logger.py --id ID [--count N]

It attaches when the constellation is up (waiting for it), reads ``cot/delivered`` as the actor
does, and stops on Ctrl-C or SIGTERM, after ``--count`` CoTs, or when the constellation goes
down. A summary line (``{"summary": ...}``) goes to stderr at the end.
"""

import argparse
import json
import sys

import iceoryx2 as iox2

import cotbus
from cotbus.messages import CONSTANTS


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--id", required=True, help="constellation id")
    ap.add_argument("--count", type=int, default=0, help="stop after this many CoTs (0: never)")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the constellation")
    args = ap.parse_args()

    con = cotbus.connect(args.id, timeout=args.timeout, name="cot-logger")
    vocab = cotbus.Vocab()
    cots = con.subscriber("cot/delivered")
    waitset = con.waitset()
    guard = waitset.attach_notification(cots.listener)
    print(json.dumps({"attached": args.id}), file=sys.stderr, flush=True)
    seen, gaps, last_sequence = 0, 0, None
    while con.alive() and (args.count == 0 or seen < args.count):
        _, result = waitset.wait_and_process_with_timeout(iox2.Duration.from_millis(200))
        if result in (iox2.WaitSetRunResult.TerminationRequest, iox2.WaitSetRunResult.Interrupt):
            break
        for header, ids in cots.drain():
            # The interceptor keeps the reasoner's sequence numbers: a jump is a lost CoT.
            if last_sequence is not None and header.sequence != last_sequence + 1:
                gaps += 1
            last_sequence = header.sequence
            seen += 1
            line = {
                "episode_id": header.episode_id,
                "step": header.step,
                "sequence": header.sequence,
                "draft": header.draft,
                "policy": header.policy,
                "generation": header.policy_generation,
                "corrupted": bool(header.flags & CONSTANTS["TOKEN_FLAG_CORRUPTED"]),
                "n_tokens": header.n_tokens,
                "text": vocab.decode_cot(ids),
            }
            print(json.dumps(line), flush=True)
    del guard
    summary = {"cots": seen, "sequence_gaps": gaps, "dropped_other_schema": cots.dropped, "up": con.alive()}
    print(json.dumps({"summary": summary}), file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
