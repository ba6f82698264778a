"""Pipeline errors name the parameter at fault (a field), never a command-line flag."""

import pickle

import numpy as np
import pytest

from focusd.pipeline import process
from focusd.pipeline.errors import (
    FocusdError,
    ImageIOError,
    MissingOpticsError,
    StackError,
    parameters_of,
    worded,
)


def test_errors_carry_their_parameters_and_keep_them_through_pickle():
    plain = StackError("no parameter")
    assert plain.parameter is None and plain.parameters == ()
    one = ImageIOError("x.png: already exists (set overwrite to replace it)", parameter="overwrite")
    assert one.parameter == "overwrite" and isinstance(one, OSError)
    several = MissingOpticsError("supply focal_length_mm, f_number",
                                 parameter=["focal_length_mm", "f_number"])
    assert several.parameter == "focal_length_mm"
    assert several.parameters == ("focal_length_mm", "f_number")
    for exc in (plain, one, several):
        back = pickle.loads(pickle.dumps(exc))  # batch workers send errors between processes
        assert type(back) is type(exc) and str(back) == str(exc)
        assert back.parameters == exc.parameters


def test_worded_rewrites_whole_parameter_names_once():
    exc = StackError("f_number_virtual or k; not f_number, k2 or the_k, --k stays; k.",
                     parameter=("f_number_virtual", "k", "f_number"))
    table = {"f_number_virtual": "f_number", "f_number": "camera.f_number", "k": "--k"}
    # one pass: f_number_virtual becomes f_number, and that is not rewritten again
    assert worded(exc, table) == (
        "f_number or --k; not camera.f_number, k2 or the_k, --k stays; --k.")
    # a parameter the table lacks stays as it is; an error without parameters is untouched
    assert worded(exc, {}) == str(exc)
    assert worded(StackError("k is not a parameter here"), table) == "k is not a parameter here"


def test_a_front_end_error_raised_from_a_pipeline_error_is_worded_by_its_parameters():
    class FrontEndError(FocusdError, ValueError):
        pass

    try:
        try:
            raise StackError("focus_index must be in 0..3", parameter="focus_index")
        except StackError as inner:
            raise FrontEndError(str(inner)) from inner
    except FrontEndError as outer:
        assert parameters_of(outer) == ("focus_index",)
        assert worded(outer, {"focus_index": "focus"}) == "focus must be in 0..3"
    # raised from None: the front end has worded the message itself
    try:
        try:
            raise StackError("k must be in (-1, 100]", parameter="k")
        except StackError as inner:
            raise FrontEndError(f"column k: {inner}") from None
    except FrontEndError as outer:
        assert parameters_of(outer) == ()
        assert worded(outer, {"k": "--k"}) == "column k: k must be in (-1, 100]"


def test_pipeline_errors_name_the_parameter():
    with pytest.raises(StackError) as k:
        process.check_reduced_request(k=500)
    assert k.value.parameter == "k"
    with pytest.raises(StackError) as n:
        process.check_reduced_request(f_number_virtual=0.001)
    assert n.value.parameter == "f_number_virtual"
    frames = np.random.default_rng(0).integers(0, 255, (4, 32, 48, 3), dtype=np.uint8)
    plain = process.PreparedStack(frames, align="none")
    with pytest.raises(StackError, match="0..3") as index:
        plain.composite(mode="reduced", focus_index=7, k=1.0)
    assert index.value.parameter == "focus_index"
    with pytest.raises(MissingOpticsError) as distance:
        plain.composite(mode="reduced", focus_dpt=1.0, k=1.0)
    assert distance.value.parameter == "focus_dpt"
    assert set(distance.value.parameters) == {"focus_dpt", "lens_positions_dpt", "focus_index"}
    for exc in (k.value, n.value, index.value, distance.value):
        assert "--" not in str(exc), exc
    with pytest.raises(StackError) as positive:
        process.PreparedStack(frames, focal_length_mm=-1)
    assert positive.value.parameter == "focal_length_mm"
