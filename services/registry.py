"""Where the `vlnav` commands are declared: every module with a ``COMMANDS`` tuple, named here once.

The CLI registers these modules' commands and the stack description looks a service's config class up in them
(services/stack/description.py). A module that declares commands and is missing here is a test failure
(tests/foundation/test_cli_start.py), not a command that silently does not exist. Strings, not imports: a
`vlnav` start imports only the module of the command it runs (services/cli_index.py)."""

from __future__ import annotations

SERVICE_COMMAND_MODULES: tuple[str, ...] = (
    "vlnav.services.sim.commands",
    "vlnav.services.expert.commands",
    "vlnav.services.encoder.commands",
    "vlnav.services.encoder.pretrain_commands",
    "vlnav.services.learner.commands",
    "vlnav.services.recorder.commands",
    "vlnav.services.stack.commands",
    "vlnav.services.experiments.commands",
    "vlnav.services.experiments.expert_commands",
    "vlnav.services.experiments.report_commands",
    "vlnav.services.experiments.video_commands",
    "vlnav.services.datasets.export_commands",
    "vlnav.services.deploy.k8s_commands",
    "vlnav.services.deploy.swarm_commands",
)
"""The services' and orchestrators' commands, each a config class the stack can start as a child."""

TOOL_COMMAND_MODULES: tuple[str, ...] = ("vlnav.services.commands",)
"""The top-level tools (status, router, ...)."""

BENCH_MODULE = "vlnav.services.bench.commands"
"""`vlnav bench ...`: registered last, and never looked up by the stack."""

COMMAND_MODULES: tuple[str, ...] = (*TOOL_COMMAND_MODULES, *SERVICE_COMMAND_MODULES, BENCH_MODULE)
"""Every module the CLI registers, in the order it registers them."""
