"""Frame codecs: encode and decode time and size of colour and depth at 1280 x 720 (a sim frame scaled up).

    .venv/bin/python benchmarks/bench_codecs.py DATASET [--repeat 30]
"""

from __future__ import annotations

import argparse
import functools
import glob
import time

import cv2
import numpy as np
from numcodecs import Blosc, Zstd


def timed(fn, repeat: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t) / repeat * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--repeat", type=int, default=30)
    a = ap.parse_args()
    f = sorted(glob.glob(f"{a.dataset}/depth/*.png"))[len(glob.glob(f"{a.dataset}/depth/*.png")) // 2]
    d = cv2.resize(cv2.imread(f, cv2.IMREAD_UNCHANGED), (1280, 720), interpolation=cv2.INTER_NEAREST)
    c = cv2.resize(cv2.imread(f.replace("/depth/", "/color/")), (1280, 720), interpolation=cv2.INTER_LINEAR)
    print("| stream | codec | bytes | encode ms | decode ms |\n|---|---|---|---|---|")
    png = lambda x: cv2.imencode(".png", x, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()  # noqa: E731
    dec = lambda b, flag: cv2.imdecode(np.frombuffer(b, np.uint8), flag)  # noqa: E731
    rows = [("depth", "PNG (level 1)", png(d), lambda: png(d), lambda b: dec(b, cv2.IMREAD_UNCHANGED))]
    for name, codec in (("Blosc LZ4 + byte shuffle (default)", Blosc("lz4", 5, Blosc.SHUFFLE)),
                        ("Blosc Zstd 1 + bit shuffle", Blosc("zstd", 1, Blosc.BITSHUFFLE)), ("Zstd 1", Zstd(1))):
        rows.append(
            ("depth", name, codec.encode(d), (lambda c_=codec: c_.encode(d)), (lambda b, c_=codec: c_.decode(b)))
        )
    for q in (90, 95):
        jpg = lambda q_=q: cv2.imencode(".jpg", c, [cv2.IMWRITE_JPEG_QUALITY, q_])[1].tobytes()  # noqa: E731
        rows.append(
            ("colour", f"JPEG q{q}" + (" (default)" if q == 90 else ""), jpg(), jpg, lambda b: dec(b, cv2.IMREAD_COLOR))
        )
    rows.append(("colour", "PNG (level 1)", png(c), lambda: png(c), lambda b: dec(b, cv2.IMREAD_COLOR)))
    for stream, name, blob, enc, decode in rows:
        print(
            f"| {stream} | {name} | {len(blob):,} | {timed(enc, a.repeat):.2f} "
            f"| {timed(functools.partial(decode, blob), a.repeat):.2f} |"
        )


if __name__ == "__main__":
    main()
