import pytest

from datagen.schema import CHANNELS, parse_channels
from datagen.errors import InputError


def test_parse_channels_orders_and_rejects():
    assert parse_channels("s_next,s,a_prev,s_prev") == ("s_prev", "a_prev", "s", "s_next")
    assert parse_channels("none") == ()
    assert parse_channels(list(CHANNELS)) == CHANNELS
    with pytest.raises(InputError, match="unknown channel 'x'"):
        parse_channels("s,x")
