"""modfl.testing: contract checks for plugin authors' own test suites.

    from modfl.testing import check_model_plugin, check_strategy_plugin
    def test_my_model():    check_model_plugin(MY_MODEL_SPEC, MY_TASK_SPEC)
    def test_my_strategy(): check_strategy_plugin(MY_STRATEGY_SPEC, {"zeta": 2})

Every check raises `ContractViolation` (an AssertionError) listing each problem with how to fix it; see
docs/plugins.md for what each check guarantees.
"""

from modfl.testing.aggregator_checks import check_aggregator, check_aggregator_plugin
from modfl.testing.codec_checks import check_codec, check_codec_plugin
from modfl.testing.cost_checks import check_cost_matches_ledger
from modfl.testing.driver import PhaseRecord, StrategyDriver
from modfl.testing.harness import build_federation, context_for_model, context_from_state
from modfl.testing.observer_checks import check_observer, check_observer_plugin
from modfl.testing.model_checks import check_frozen_modules_unchanged, check_model, first_batch
from modfl.testing.partition_checks import check_partition
from modfl.testing.spec_checks import check_spec
from modfl.testing.strategy_checks import check_state_roundtrip, check_strategy, default_model
from modfl.testing.suite import check_model_plugin, check_strategy_plugin
from modfl.testing.task_checks import check_task, check_task_reproducible
from modfl.testing.violation import ContractViolation

__all__ = [
    "ContractViolation", "StrategyDriver", "PhaseRecord",
    "check_partition", "check_model", "check_frozen_modules_unchanged", "check_task", "check_task_reproducible",
    "check_spec", "check_strategy", "check_state_roundtrip", "check_cost_matches_ledger",
    "check_model_plugin", "check_strategy_plugin", "check_codec", "check_codec_plugin",
    "check_aggregator", "check_aggregator_plugin", "check_observer", "check_observer_plugin",
    "build_federation", "context_for_model", "context_from_state", "default_model", "first_batch",
]
