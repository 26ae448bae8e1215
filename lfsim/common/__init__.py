"""Shared plumbing of lfsim and lftrain: settings loading and errors (:mod:`.settings`,
:mod:`.errors`), atomic outputs and locks (:mod:`.io`), unit conversions (:mod:`.units`), the finite-values test (:mod:`.finite`), machine
facts (:mod:`.sysinfo`), the shipped configs and scenes (:mod:`.resources`) and figures
(:mod:`.plots`). Imports nothing else of lfsim."""
