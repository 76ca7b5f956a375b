"""wecs_experiments.kernel_cache: cached batch kernels are dropped when their sources change.

A module with one cached numba kernel is imported in fresh processes: the first compiles,
the second loads the cache; once the digest beside the cache no longer matches the
project's sources (as after an edit of a module the kernel calls), the next process
compiles afresh and notes the current digest, and the one after loads again.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from wecs_experiments.kernel_cache import sources_digest

MODULE = '''
from numba import njit

from wecs_experiments.kernel_cache import refresh


@njit(cache=True)
def plus_one(x):
    return x + 1


refresh(__name__)
'''

PROBE = '''
import json, sys
sys.path.insert(0, sys.argv[1])
import kmod
assert kmod.plus_one(1) == 2
st = kmod.plus_one.stats
print(json.dumps([sum(st.cache_hits.values()), sum(st.cache_misses.values())]))
'''


def _run(folder: Path) -> tuple[int, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, str(folder)], capture_output=True,
                         text=True, check=True).stdout
    hits, misses = json.loads(out.strip().splitlines()[-1])
    return hits, misses


def test_stale_digest_drops_the_cached_code(tmp_path: Path) -> None:
    (tmp_path / "kmod.py").write_text(MODULE)
    assert _run(tmp_path) == (0, 1)  # compiled and saved
    assert _run(tmp_path) == (1, 0)  # loaded
    stamp = tmp_path / "__pycache__" / "kmod.sources"
    assert stamp.read_text() == sources_digest()
    stamp.write_text("digest of other sources")
    assert _run(tmp_path) == (0, 1)  # dropped, compiled again
    assert stamp.read_text() == sources_digest()
    assert _run(tmp_path) == (1, 0)
