"""The ``dilong`` command and the applications at the top of the stack (`benchmarks.cli.demo`).

Each package adds the subcommands that are about it (`predictors.cli`: data, predict;
`dilong_env.cli`: env; `agents.cli`: agent); `benchmarks.cli.main` assembles them with bench and
demo, so no import runs from a lower layer to a higher one.
"""
