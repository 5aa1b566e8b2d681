"""``zipmvs-reconstruct --ray``: depth maps of many inputs on Ray actors.

* :mod:`.cluster` parses ``--ray`` and connects to Ray (loopback only for a local cluster);
* :mod:`.worker` is the actor: it loads the network once and estimates one view per call;
* :mod:`.scheduler` keeps every actor busy, retries the views of an actor that died;
* :mod:`.view_store` keeps each finished view as an atomic file, so ``--resume`` skips it;
* :mod:`.job` ties them to the inputs: load, schedule, fuse, write, summarise.

Nothing here imports ``ray`` at import time: the package works without it (``pip install
'.[distributed]'`` adds it).
"""
