"""The sample cache of the wide-viewpoint model (session 4): the view grid at four elevations and
query viewpoints spread further towards top-down and tilted photos than the CacheConfig defaults.

    .venv/bin/python benchmarks/build_cache_wide.py OUT_DIR MANIFEST.json [MANIFEST.json ...]

Why (benchmarks/trials.md, session 4): the session-3 default fails on views from above. It scores 7%
on novel-set queries above 45 deg elevation and 0-2% on LM-O instances there (39% of LM-O), and it
was trained on 80% low-elevation queries with views only at elevations 0 and 30.
"""

import sys

from pfs_cli.data.cache import CacheConfig
from pfs_cli.data.cache_build import build_cache

WIDE = CacheConfig.wide(view_size_px=64, n_queries=16)

if __name__ == "__main__":
    out, manifests = sys.argv[1], sys.argv[2:]
    rep = build_cache(manifests, out, WIDE, workers=2, splits=("train", "val"), progress=False)
    print(rep.to_dict(), flush=True)
