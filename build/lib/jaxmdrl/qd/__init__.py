"""jaxmdrl.qd: MAP-Elites with fixed-capacity archives, as pure JAX functions.

- Archives: :class:`MapElitesArchive` over a :class:`GridTessellation` (arithmetic cell
  index) or a :class:`CVTTessellation` (centroids computed once, fused nearest-centroid
  search); :func:`archive_init`, :func:`archive_insert` (best of batch per cell, invalid
  or rejected candidates dropped by an out-of-range scatter), :func:`archive_metrics`.
- Variation: :func:`isoline_variation` (iso+line-DD), :func:`gaussian_mutation`,
  :func:`sampled_mutation` / :func:`sampled_genotypes` (Sferes2's ``gen::Sampled``, Cully
  et al. 2015's operator), :func:`uniform_genotypes`, :func:`select_uniform`.
- Algorithm: :class:`MapElitesConfig`, :class:`MapElitesState`, :func:`map_elites_init`,
  :func:`ask`, :func:`tell`, :func:`step` (a ``lax.scan`` body), :func:`run_chunk`,
  :func:`make_run_chunk`.
- CMA-ME (Fontaine et al. 2020): :class:`CMAMEConfig`, :class:`CMAMEState`,
  :func:`cma_me_init`, :func:`cma_me_ask`, :func:`cma_me_tell`, :func:`cma_me_step`,
  :func:`cma_me_run_chunk`: E CMA-ES emitters (improvement or optimizing ranking) over the
  same archives; CMA-MAE (Fontaine & Nikolaidis 2023) is ``CMAMEConfig(learning_rate=,
  threshold_min=)``, its annealed thresholds a :class:`ThresholdArchive`.
- Driver: :func:`run_map_elites` (chunks, progress bar, atomic checkpoints, bit-for-bit
  resume, host-side evaluation), :func:`save_archive`, :func:`load_archive`.
- Test function: :func:`arm` (planar arm).
"""

from jaxmdrl.qd._archive import (CVTTessellation, GridTessellation, MapElitesArchive,
                                 archive_init, archive_insert, archive_metrics,
                                 cvt_tessellation, grid_tessellation)
from jaxmdrl.qd._cma_me import (CMAMEConfig, CMAMEState, ThresholdArchive, cma_me_ask,
                                cma_me_init, cma_me_run_chunk, cma_me_step, cma_me_tell)
from jaxmdrl.qd._driver import MapElitesResult, load_archive, run_map_elites, save_archive
from jaxmdrl.qd._map_elites import (MapElitesConfig, MapElitesState, ask, make_run_chunk,
                                    map_elites_init, run_chunk, step, tell)
from jaxmdrl.qd._tasks import arm
from jaxmdrl.qd._variation import (gaussian_mutation, isoline_variation, sampled_genotypes,
                                   sampled_mutation, select_uniform, uniform_genotypes)

__all__ = [
    "CVTTessellation", "GridTessellation", "MapElitesArchive", "archive_init",
    "archive_insert", "archive_metrics", "cvt_tessellation", "grid_tessellation",
    "MapElitesResult", "load_archive", "run_map_elites", "save_archive",
    "MapElitesConfig", "MapElitesState", "ask", "make_run_chunk", "map_elites_init",
    "run_chunk", "step", "tell", "arm", "gaussian_mutation", "isoline_variation",
    "sampled_genotypes", "sampled_mutation", "select_uniform", "uniform_genotypes",
    "CMAMEConfig", "CMAMEState", "ThresholdArchive", "cma_me_ask", "cma_me_init",
    "cma_me_run_chunk", "cma_me_step", "cma_me_tell",
]
