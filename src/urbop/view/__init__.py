"""The live view in the browser (``--view``): a latest-value feed the loops publish to
(:mod:`urbop.view.feed`) and an aiohttp server on loopback that shows it (:mod:`urbop.view.server`,
the optional extra ``urbop[view]``). Fed by the loops, never waited on by them; it imports
nothing of urbop above ``config``/``errors``."""
