"""training/cli.py: init train's fine-tuning options (``PseudoFlags``): their checks and the command line the
provenance records (the command's own refusals through the CLI are in tests/init/test_lifter_flags.py)."""

from __future__ import annotations

import pytest


def test_the_fine_tuning_options_are_recorded_as_a_command_line_would_give_them():
    """The provenance's command: every dataset, the options that differ from their defaults, the weight always."""
    from pathlib import Path

    from bundlebody.errors import BundleBodyError
    from bundlebody.training.cli import PseudoFlags

    plain = PseudoFlags((Path("a"), Path("b")))
    assert plain.flags() == " --pseudo-labels a --pseudo-labels b --pseudo-weight 0.5"
    full = PseudoFlags((Path("a"),), 0.1, "full", True, Path("l.pt"), 0.25, 0.05, 3e-4)
    assert full.flags() == (" --pseudo-labels a --pseudo-fraction 0.1 --pseudo-loss full --no-selection --pseudo-weight 0.25"
                            " --pseudo-teacher 0.05 --pseudo-prior 0.0003 --init-from l.pt")  # fmt: skip
    plain.check()
    full.check()
    for bad, where in ((PseudoFlags(()), "--init-from"), (PseudoFlags((Path("a"),), loss="l1"), "--pseudo-loss"),
                       (PseudoFlags((Path("a"),), weight=0.0), "--pseudo-weight"), (PseudoFlags((Path("a"),), teacher=float("nan")), "--pseudo-teacher"),
                       (PseudoFlags((Path("a"),), prior=-1e-4), "--pseudo-prior")):  # fmt: skip
        with pytest.raises(BundleBodyError) as error:
            bad.check()
        assert error.value.where == where
