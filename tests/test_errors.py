"""bundlebody.errors.BundleBodyError: the one-line ``where: message`` format, the ``where`` attribute, and
that both survive pickling (errors cross process boundaries in the data engine's workers)."""

from __future__ import annotations

import pickle

import pytest

from bundlebody.errors import BundleBodyError


def test_the_place_at_fault_prefixes_the_message():
    error = BundleBodyError("expected 3 numbers, got 2", where="skeleton.asf:12")
    assert str(error) == "skeleton.asf:12: expected 3 numbers, got 2"
    assert error.where == "skeleton.asf:12" and error.args == ("skeleton.asf:12: expected 3 numbers, got 2",)


@pytest.mark.parametrize("where", [None, ""])
def test_without_a_place_the_message_is_unchanged(where):
    error = BundleBodyError("no frames", where=where)
    assert str(error) == "no frames" and error.where == where


def test_where_is_keyword_only_and_the_error_is_an_exception():
    with pytest.raises(TypeError):
        BundleBodyError("message", "where")  # type: ignore[misc]
    with pytest.raises(Exception, match=r"^--workers: must be >= 1, got 0$"):
        raise BundleBodyError("must be >= 1, got 0", where="--workers")


def test_pickling_keeps_the_message_and_the_place_without_repeating_it():
    error = BundleBodyError("not a file", where="--prior /tmp/p.npz")
    back = pickle.loads(pickle.dumps(error))
    assert type(back) is BundleBodyError
    assert str(back) == "--prior /tmp/p.npz: not a file" and back.where == "--prior /tmp/p.npz"
    plain = pickle.loads(pickle.dumps(BundleBodyError("plain")))
    assert str(plain) == "plain" and plain.where is None
