"""The QA dashboard: HTML and SVG primitives (:mod:`~pipeline.dashboard.html`), the index page and
data files (:mod:`~pipeline.dashboard.index`), the take pages (:mod:`~pipeline.dashboard.take_page`),
the file layout they share (:mod:`~pipeline.dashboard.layout`) and the static assets shipped beside
the pages (``assets/``)."""
