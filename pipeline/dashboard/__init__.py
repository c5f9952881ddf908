"""The QA dashboard's HTML, SVG plots and the static assets shipped beside the pages."""
