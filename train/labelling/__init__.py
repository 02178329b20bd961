"""The labelling page for people: an HTTP server over a dataset's pairs and videos
(`train.labelling.server`), its page (``page/``), and ``python -m train.labelling``."""
