"""The mutation suite's machinery (tests/test_hostile_inputs.py): the pristine inputs
(:mod:`tests.hostile.inputs`), the seeded damages (:mod:`tests.hostile.damage`) and the runner
that feeds a damaged file to a command line and checks the policy (:mod:`tests.hostile.harness`)."""
