name: clean
version: 1
implementation: stages.clean
partition: take
description: swaps and spikes repaired, gaps filled (spline / PCA / rigid body), zero-phase low-pass, head-stabilised face with per-sample provenance
inputs:
  raw: {stage: ingest}
parameters:
  max_spline_gap_s: 0.2      # gaps up to this long may be filled by a spline of the marker itself
  max_gap_s: 1.0             # longer gaps stay missing (status 255) and are reported
  rigid_max_gap_s: null      # head markers: rigid fill from >= 3 other head markers; null = any length
  spline_degree: 3           # 3 cubic, 5 quintic
  short_gap_method: auto     # pca: donors first for every gap, spline where donors lack |
                             # spline: spline up to max_spline_gap_s | auto: pca with head markers

  min_donors: 6              # PCA fill needs this many face markers present over the whole gap
  pca_variance: 0.999        # share of donor variance kept by the PCA regression
  pca_max_train: 3000        # training frames, evenly subsampled
  pca_min_train: 50
  spike_k: 8.0               # robust sigmas (1.4826 MAD) for spikes and swap candidates
  spike_min_mm: 2.0          # a spike is at least this far from its neighbours' fit
  spike_window: 7            # frames of the running median
  swap_min_mm: 4.0           # a jump at least this large may be a label swap
  swap_ratio: 0.3            # swapped labels cost below this share of the kept labels' cost
  swap_window: 5             # frames back to the last sample compared with
  cutoff_hz: null            # null: chosen per take from the data (cutoff_method)
  cutoff_method: autocorr    # autocorr (whitest residual) | residual (Winter)
  cutoff_min_hz: 3.0
  cutoff_max_hz: 20.0
  filter_order: 4            # Butterworth order of one pass (run forward and backward)
  head_cutoff_hz: 3.0        # head markers are low-passed here before the head pose is fitted
  still_cutoff_hz: 3.0       # markers at rest get this lower cut-off (null: off)
  still_speed_mm_s: [3.0, 6.0]  # at rest below, moving above; blended in between
  neutral_frame: null        # null: the take's neutral_frame from the corpus, else automatic
  neutral_search_s: 2.0      # automatic neutral frame: lowest motion in the first seconds
  head_labels: null          # null: the markerset's head labels
outputs: [clean.npz, clean.c3d, report.json]
publish:
  clean.c3d: "takes/{take}.clean.c3d"
  report.json: "takes/{take}.clean.json"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [take.c3d, take.neutral_frame, markerset.head]
