import torch

from icg_lightning.padding import pad_to_multiple, unpad


def test_pad_round_trip_and_sizes():
    x = torch.arange(2 * 3 * 37 * 70, dtype=torch.float32).reshape(2, 3, 37, 70)
    padded, pads = pad_to_multiple(x, 32)
    assert padded.shape[-2:] == (64, 96)
    assert pads == (0, 26, 27, 0)
    assert torch.equal(unpad(padded, pads), x)
    # replicate padding: the added top rows repeat the first row, the right columns the last column
    assert torch.equal(padded[:, :, 0, :70], x[:, :, 0, :])
    assert torch.equal(padded[:, :, 27:, 69], padded[:, :, 27:, 95])


def test_no_padding_needed():
    x = torch.rand(1, 1, 64, 128)
    padded, pads = pad_to_multiple(x, 32)
    assert padded is x and pads == (0, 0, 0, 0)
    assert torch.equal(unpad(x, pads), x)
