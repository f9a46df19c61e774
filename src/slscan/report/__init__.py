"""The HTML report of one archive: figures (PNG beside index.html) and the page."""
