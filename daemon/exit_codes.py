"""The daemon's exit status, for systemd and scripts (the unit: ``RestartPreventExitStatus=2 3``).

* 0: stopped as asked (SIGTERM, ``--duration``), everything saved. Not restarted.
* 1: runtime fault: the map could not be saved, the core failed on every frame, an unexpected
  error. Restarted (``Restart=on-failure``).
* 2: configuration error: a wrong key or value, an unusable map file; one line names it. Not
  restarted: a restart cannot fix it.
* 3: unusable installation: a missing or broken dependency, a core that cannot be compiled; one
  line names it. Not restarted.
* 74 (sysexits' EX_IOERR): map rows the daemon accepted could not be written at shutdown, nor
  journaled anywhere: lost (one line names them; the committed map is intact). Restarted.
* 75 (EX_TEMPFAIL): map rows could not be written at shutdown (a full disk) and wait in a journal
  that the next start replays (one line names it). Restarted.
"""

OK = 0
RUNTIME_FAULT = 1
CONFIG_ERROR = 2
UNUSABLE_INSTALL = 3
MAP_LOST = 74  # = map_store.EXIT_LOST
MAP_JOURNALED = 75  # = map_store.EXIT_JOURNALED
