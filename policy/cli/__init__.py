"""The policy package's commands (``[project.scripts]`` entry points), one module per command:
command ``policy-VERB`` is ``policy.cli.VERB.VERB_main(argv=None) -> int`` (chid.cli's naming
rule; ``policy-eval`` is :func:`policy.cli.evaluate.eval_main`). Each module parses and checks
its arguments, calls the library, and prints; the library modules hold no argparse. This is the
last room of the package: it may import every other, and none imports it.
"""
