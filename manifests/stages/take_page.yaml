name: take_page
version: 4                      # 2: the mouth std (the paper's) and the all-points std, each named; 3: the mouth markers by their labels exactly; 4: the blendshape reconstruction error (with that deformer)
implementation: stages.take_page
partition: sentence_character
description: the dashboard's page of one take (out/qa/takes/<character>_<sentence>.html), cached like any item; its findings and trend come from the dashboard's data/<character>.js
inputs:
  stats: {stage: stats}
  # After the renders and the USD layer, so the page shows what they published. Optional: a
  # failed render leaves the page without renders, and the page is made again once it succeeds.
  renders: {stage: render, optional: true}
  usd: {stage: usd, optional: true}
outputs: [page.html]
publish:
  page.html: "qa/takes/{character}_{sentence}.html"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [sentence.text]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.11, published_mb: 0.11, seconds: 0.11}
