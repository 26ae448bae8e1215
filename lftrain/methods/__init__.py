"""The reconstruction methods side by side: the tomographic baselines (:mod:`.weights`, the
weight matrix of paper Eq. 2; :mod:`.mart`, MART and PR-MART), slow exact references
(:mod:`.reference`), and the registry every command uses (:mod:`.registry`)."""
