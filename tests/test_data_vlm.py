"""LLaVA v1.5 source: good rows become examples, bad rows are counted and named, images load."""

import json

import numpy as np
import pytest
from PIL import Image

from ecot_jax.data.vlm import load_llava


def good_row(row_id, image=None, turns=(("human", "<image>\nWhat is on the table?"), ("gpt", "A red cup."))):
    row = {"id": row_id, "conversations": [{"from": role, "value": text} for role, text in turns]}
    if image is not None:
        row["image"] = image
    return row


@pytest.fixture
def image_root(tmp_path):
    root = tmp_path / "images"
    (root / "coco").mkdir(parents=True)
    pixels = np.zeros((40, 60, 3), np.uint8)
    pixels[:, :30] = (255, 0, 0)    # left half red, right half blue
    pixels[:, 30:] = (0, 0, 255)
    Image.fromarray(pixels).save(root / "coco" / "a.jpg", quality=95)
    Image.fromarray(pixels).save(root / "coco" / "b.png")
    return root


def write(tmp_path, rows):
    path = tmp_path / "llava.json"
    path.write_text(json.dumps(rows))
    return str(path)


def test_rows_become_examples_with_image_placeholder_stripped(tmp_path, image_root):
    rows = [
        good_row("img", "coco/a.jpg"),
        good_row("text-only", None, (("human", "Say hi."), ("gpt", "Hi!"), ("human", "Again <image>"), ("gpt", "Hi."))),
    ]
    source = load_llava(write(tmp_path, rows), str(image_root))
    first, second = source.examples
    assert first.row_id == "img" and first.image_path == str(image_root / "coco" / "a.jpg")
    assert first.turns == (("human", "What is on the table?"), ("gpt", "A red cup."))
    assert second.image_path is None
    assert second.turns == (("human", "Say hi."), ("gpt", "Hi!"), ("human", "Again"), ("gpt", "Hi."))
    assert source.bad_rows == {}
    assert source.summary().endswith("2 rows, 2 usable")


def test_bad_rows_are_counted_skipped_and_named(tmp_path, image_root):
    rows = [
        good_row("ok", "coco/b.png"),
        good_row("no-file", "coco/missing.jpg"),
        {"id": "no-conv"},
        {"id": "empty-conv", "conversations": []},
        good_row("gpt-first", None, (("gpt", "A"), ("human", "Q"))),
        good_row("two-humans", None, (("human", "Q"), ("human", "Q2"))),
        good_row("ends-human", None, (("human", "Q"), ("gpt", "A"), ("human", "Q2"))),
        good_row("empty-answer", None, (("human", "Q"), ("gpt", "  "))),
        good_row("image-only-prompt", "coco/a.jpg", (("human", "<image>"), ("gpt", "A"))),
        {"id": "turn-not-dict", "conversations": ["human: hi"]},
        {"id": "value-not-str", "conversations": [{"from": "human", "value": 3}, {"from": "gpt", "value": "A"}]},
        {"id": "bad-image-field", "image": 7, "conversations": [{"from": "human", "value": "Q"},
                                                                 {"from": "gpt", "value": "A"}]},
        "not a row",
    ]
    source = load_llava(write(tmp_path, rows), str(image_root))
    # An image-only question is kept (Prismatic trains on it): the human turn is just empty.
    assert [example.row_id for example in source.examples] == ["ok", "image-only-prompt"]
    assert source.examples[1].turns == (("human", ""), ("gpt", "A"))
    assert source.bad_rows == {
        "missing image": ["no-file"],
        "missing or empty conversations": ["no-conv", "empty-conv"],
        "wrong role order": ["gpt-first", "two-humans", "ends-human"],
        "empty answer": ["empty-answer"],
        "malformed turn": ["turn-not-dict", "value-not-str"],
        "malformed image field": ["bad-image-field"],
        "malformed row": ["#12"],
    }
    summary = source.summary()
    assert "13 rows, 2 usable, 11 skipped" in summary
    assert "wrong role order: 3 (ids gpt-first, two-humans, ends-human)" in summary


def test_all_rows_bad_is_fatal_and_names_the_file(tmp_path, image_root):
    path = write(tmp_path, [good_row("x", "coco/gone.jpg"), {"id": "y"}])
    with pytest.raises(ValueError, match="no usable vision-language rows") as error:
        load_llava(path, str(image_root))
    assert path in str(error.value) and "missing image: 1 (ids x)" in str(error.value)


def test_not_a_list_and_missing_file_are_clear_errors(tmp_path, image_root):
    with pytest.raises(ValueError, match="list of rows"):
        load_llava(write(tmp_path, {"id": 1}), str(image_root))
    with pytest.raises(FileNotFoundError, match="vlm_json"):
        load_llava(str(tmp_path / "missing.json"), str(image_root))


def test_dataset_decodes_resizes_and_marks_text_only_rows(tmp_path, image_root):
    rows = [good_row("a", "coco/a.jpg"), good_row("t"), good_row("b", "coco/b.png")]
    source = load_llava(write(tmp_path, rows), str(image_root))
    elements = list(source.dataset(seed=0, train=False, image_size=32).as_numpy_iterator())
    assert [int(e["index"]) for e in elements] == [0, 1, 2]
    assert [bool(e["has_image"]) for e in elements] == [True, False, True]
    image = elements[2]["image"]
    assert image.shape == (32, 32, 3) and image.dtype == np.uint8
    assert tuple(image[16, 2]) == (255, 0, 0) and tuple(image[16, 29]) == (0, 0, 255)
    assert not elements[1]["image"].any()


def test_train_stream_is_sharded_repeated_and_deterministic(tmp_path, image_root):
    rows = [good_row(str(i)) for i in range(10)]
    source = load_llava(write(tmp_path, rows), str(image_root))

    def take(seed, shard_index):
        ds = source.dataset(seed=seed, train=True, shard_index=shard_index, num_shards=2, image_size=8)
        return [int(e["index"]) for e in ds.take(15).as_numpy_iterator()]

    assert take(0, 0) == take(0, 0)
    assert take(0, 0) != take(1, 0)
    assert set(take(0, 0)) == {0, 2, 4, 6, 8} and set(take(0, 1)) == {1, 3, 5, 7, 9}


def test_a_corrupt_image_skips_its_row_names_the_file_and_too_many_fail(tmp_path, image_root):
    """One undecodable image must not kill a run with TensorFlow's `Unknown image file format`."""
    (image_root / "coco" / "broken.jpg").write_bytes(b"<html>not an image</html>")
    good_bytes = (image_root / "coco" / "a.jpg").read_bytes()
    (image_root / "coco" / "truncated.jpg").write_bytes(good_bytes[:len(good_bytes) // 3])
    rows = [good_row("a", "coco/a.jpg"), good_row("x", "coco/broken.jpg"), good_row("t"),
            good_row("y", "coco/truncated.jpg"), good_row("b", "coco/b.png")]
    source = load_llava(write(tmp_path, rows), str(image_root))
    elements = list(source.dataset(seed=0, train=False, image_size=32).as_numpy_iterator())
    assert [int(e["index"]) for e in elements] == [0, 2, 4]
    assert sorted(source.bad_images) == [str(image_root / "coco" / "broken.jpg"),
                                         str(image_root / "coco" / "truncated.jpg")]
    assert "Unknown image file format" in source.bad_images[str(image_root / "coco" / "broken.jpg")]
    source.check_bad_images()  # 2 bad files is within the allowance
    for i in range(20):
        source.record_bad_image(f"/images/bad_{i}.jpg", "Unknown image file format")
    with pytest.raises(ValueError, match=r"22 image files under .* cannot be decoded \(more than 16 of 4 image rows\)"):
        source.check_bad_images()
