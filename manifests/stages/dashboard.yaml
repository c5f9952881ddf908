name: dashboard
version: 1
implementation: stages.dashboard
partition: corpus
cache: false                    # rebuilt every run: it shows the run id, the database's trend and the renders present now
description: static QA dashboard (out/qa/index.html, one page per take) from the statistics, the qa findings and the database; offline, no network
inputs:
  stats: {stage: stats, all: true}
  qa: {stage: qa}                # after qa: the database holds this run
  renders: {stage: render, all: true}   # after the renders and USD: previews link to what is published
  usd: {stage: usd, all: true}
parameters:
  trend_runs: 60                 # trends show this many latest runs
  db_path: qa/stats.sqlite       # relative to the output dir; used only if qa's summary.json names none
outputs: [site/index.html, site/assets/dashboard.css, site/assets/dashboard.js]
publish:
  "site/*.html": "qa/"
  "site/takes/*.html": "qa/takes/"
  "site/assets/*": "qa/assets/"
