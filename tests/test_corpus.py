"""Language corpus: blocks, caching, offline English source, bad inputs."""
import pytest
import torch

from torchrl_lamo.datasets import LanguageCorpus, smollm2_tokenizer

TEXT_A = "The cat sat on the mat. " * 200
TEXT_B = "A second document, with different words in it, follows here. " * 150


@pytest.fixture(scope="module")
def tokenizer():
    try:
        return smollm2_tokenizer()
    except ImportError as err:
        pytest.skip(str(err))


def test_file_blocks_and_cache(tokenizer, tmp_path, monkeypatch):
    fa, fb = tmp_path / "a.txt", tmp_path / "b.txt"
    fa.write_text(TEXT_A)
    fb.write_text(TEXT_B)
    cache = tmp_path / "cache"
    c = LanguageCorpus(tokenizer, source="files", files=[fa, fb], block_len=64, cache_dir=cache)
    stream = (tokenizer(TEXT_A, add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id]
              + tokenizer(TEXT_B, add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id])
    n = len(stream) // 64
    assert c.blocks.shape == (n, 64) and c.blocks.dtype == torch.long and len(c) == n
    assert c.blocks.flatten().tolist() == stream[: n * 64]
    assert c.sample(3, torch.Generator().manual_seed(0)).shape == (3, 64)
    files = list(cache.iterdir())
    assert len(files) == 1 and not files[0].name.startswith(".tmp")
    def no_tokenizing(*a, **k):
        raise AssertionError("the corpus was tokenised again instead of read from the cache")

    monkeypatch.setattr(LanguageCorpus, "_tokenize", staticmethod(no_tokenizing))
    c2 = LanguageCorpus(tokenizer, source="files", files=[fa, fb], block_len=64, cache_dir=cache)
    assert torch.equal(c2.blocks, c.blocks)
    monkeypatch.undo()
    c3 = LanguageCorpus(tokenizer, source="files", files=[fa, fb], block_len=64, cache_dir=cache, max_blocks=2)
    assert c3.blocks.shape == (2, 64)
    a = next(c.iter_batches(4, seed=1))
    b = next(c.iter_batches(4, seed=1))
    assert torch.equal(a, b)


def test_offline_english_corpus(tokenizer, tmp_path):
    c = LanguageCorpus(tokenizer, source="pydoc", block_len=1024, cache_dir=tmp_path)
    assert c.source == "pydoc" and c.blocks.shape[1] == 1024 and len(c) > 100
    text = tokenizer.decode(c.blocks[len(c) // 2])
    words = text.split()
    assert len(words) > 300 and sum(w.lower() in {"the", "a", "is", "of", "to"} for w in words) > 20


def test_bad_inputs(tokenizer, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        LanguageCorpus(tokenizer, source="files", files=[tmp_path / "missing.txt"], cache_dir=tmp_path)
    with pytest.raises(ValueError, match="needs files"):
        LanguageCorpus(tokenizer, source="files", cache_dir=tmp_path)
    with pytest.raises(ValueError, match="unknown corpus source"):
        LanguageCorpus(tokenizer, source="nope", cache_dir=tmp_path)
    short = tmp_path / "short.txt"
    short.write_text("Too short.")
    with pytest.raises(ValueError, match="fewer than one block"):
        LanguageCorpus(tokenizer, source="files", files=[short], block_len=1024, cache_dir=tmp_path)
    bad = tmp_path / "bad.txt"
    bad.write_bytes(b"\xff\xfe\xfa" * 10)
    with pytest.raises(ValueError, match="not UTF-8"):
        LanguageCorpus(tokenizer, source="files", files=[bad], cache_dir=tmp_path / "c2")
    assert bad.exists() and short.exists()


def test_info_describes_the_corpus_used(tokenizer, tmp_path):
    import hashlib
    import json

    fa = tmp_path / "a.txt"
    fa.write_text(TEXT_A)
    c = LanguageCorpus(tokenizer, source="auto", files=[fa], block_len=64, cache_dir=tmp_path / "cache", max_blocks=3)
    info = c.info()
    json.dumps(info)  # JSON-able
    assert info["source"] == "files"  # the resolved source, not "auto"
    assert info["num_blocks"] == 3 and info["block_len"] == 64 and info["total_tokens"] == 3 * 64
    assert info["stream_tokens"] == c.num_tokens > info["total_tokens"]
    assert info["cache_path"] == str(c.cache_path) and c.cache_path.exists()
    want = hashlib.sha256(c.blocks.to(torch.int64).numpy().tobytes()).hexdigest()[:16]
    assert info["sha256"] == want and len(want) == 16
    again = LanguageCorpus(tokenizer, source="files", files=[fa], block_len=64, cache_dir=tmp_path / "cache",
                           max_blocks=3).info()
    assert again == info  # read from the cache: same content, same hash
    other = LanguageCorpus(tokenizer, source="files", files=[fa], block_len=64, cache_dir=tmp_path / "cache").info()
    assert other["sha256"] != info["sha256"] and other["num_blocks"] > 3


def test_heldout_blocks_are_the_stream_end_and_never_sampled(tokenizer, tmp_path):
    fa = tmp_path / "a.txt"
    fa.write_text(TEXT_A + TEXT_B)
    full = LanguageCorpus(tokenizer, source="files", files=[fa], block_len=32, cache_dir=tmp_path / "c")
    c = LanguageCorpus(tokenizer, source="files", files=[fa], block_len=32, cache_dir=tmp_path / "c",
                       heldout_blocks=3, max_blocks=1000)
    n = len(full)
    assert len(c) == n - 3 and c.heldout.shape == (3, 32)
    torch.testing.assert_close(c.heldout, full.blocks[n - 3:])
    torch.testing.assert_close(c.blocks, full.blocks[: n - 3])
    g = torch.Generator().manual_seed(0)
    drawn = torch.cat([c.sample(4, g) for _ in range(50)])
    held = {tuple(b.tolist()) for b in c.heldout}
    train_rows = {tuple(b.tolist()) for b in c.blocks}
    # every drawn block is a training block (held-out rows that repeat text elsewhere are fine)
    assert all(tuple(b.tolist()) in train_rows for b in drawn)
    assert c.info()["heldout_blocks"] == 3 and len(held) >= 1
    with pytest.raises(ValueError, match="heldout_blocks"):
        LanguageCorpus(tokenizer, source="files", files=[fa], block_len=32, cache_dir=tmp_path / "c",
                       heldout_blocks=n)
