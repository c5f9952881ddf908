name: dashboard
version: 6                      # 3: lists the takes waiting for a manual offset; 4: mouth std and all-points std columns; 5: the placement sheet per character; 6: the blendshape error column (with that deformer)
implementation: stages.dashboard
partition: corpus
cache: false                    # rebuilt every run: it shows the run id, this run's findings and the database's trend
description: static QA dashboard (out/qa/index.html and qa/data/<character>.js for the take pages) from the statistics, the qa findings and the database; offline, no network
inputs:
  stats: {stage: stats, all: true}
  qa: {stage: qa}                # after qa: the database holds this run
  pages: {stage: take_page, all: true, optional: true}   # after the take pages: the index links those published
  align: {stage: align, all: true, optional: true}       # the takes held for a manual offset (status: held)
outputs: [site/index.html, site/assets/dashboard.css, site/assets/dashboard.js]
publish:
  "site/*.html": "qa/"
  "site/data/*.js": "qa/data/"
  "site/assets/*": "qa/assets/"
# the manifest fields run_item reads (in the cache key; nothing else reaches it): pipeline/engine/reads.py
reads: [corpus.run_id, corpus.started_at, corpus.corpus, corpus.characters, corpus.sentences, corpus.takes, corpus.output_dir]
# per item, for plan's estimate until the stage's items have run (then their measured figures):
# the 10-sentence sample at the default parameters on a 2-core machine
estimate: {output_mb: 0.035, published_mb: 0.035, seconds: 0.12}
