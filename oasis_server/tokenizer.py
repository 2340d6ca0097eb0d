"""Tokenizers and the Prismatic/Qwen prompt.

Real checkpoints carry Qwen2.5's `tokenizer.json` (loaded with `tokenizer_from_json`); random-weight test models
use `build_byte_tokenizer`, a deterministic byte-level BPE with no merges (one token per UTF-8 byte), and models
trained from scratch `build_word_tokenizer` (a token per word of their tasks). All carry Qwen's three special
tokens, so prompts are tokenised by the same code path either way.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers

IM_START, IM_END, END_OF_TEXT = "<|im_start|>", "<|im_end|>", "<|endoftext|>"
SPECIAL_TOKENS = (END_OF_TEXT, IM_START, IM_END)  # Qwen's order: 151643, 151644, 151645

PROMPT_TEMPLATE = (
    "<|im_start|>system\nYou are Qwen, created by Alibaba Cloud. You are a helpful assistant.<|im_end|>\n"
    "<|im_start|>user\nWhat action should the robot take to {instruction}?<|im_end|>\n"
    "<|im_start|>assistant\n"
)
PROMPT_TEMPLATES = {  # by OasisConfig.prompt
    "prismatic": PROMPT_TEMPLATE,
    "instruction": "<|im_start|>{instruction}<|im_end|>",
}


def _byte_to_unicode() -> dict[int, str]:
    """GPT-2's reversible byte -> printable character table (what the ByteLevel pre-tokenizer emits)."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    table = {b: chr(b) for b in printable}
    shifted = 0
    for b in range(256):
        if b not in table:
            table[b] = chr(256 + shifted)
            shifted += 1
    return table


def build_byte_tokenizer() -> Tokenizer:
    """Ids 0-255 = bytes, then `<|endoftext|>` 256, `<|im_start|>` 257, `<|im_end|>` 258 (259 in all)."""
    vocab = {char: byte for byte, char in _byte_to_unicode().items()}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS])
    return tok


UNKNOWN_WORD = "[UNK]"


def build_word_tokenizer(instructions: Iterable[str], style: str = "prismatic") -> Tokenizer:
    """One token per word or punctuation run of the prompt (template + the given instructions, lower-cased),
    id 0 = [UNK] for any other word, then Qwen's three special tokens.

    For models trained from scratch: without pretraining a byte-level prompt is ~190 tokens of which the
    instruction is a few bytes, while this one is ~45 tokens and each colour or verb is one of them.
    """
    splitter = pre_tokenizers.Whitespace()  # runs of \w, runs of other non-space characters
    words: set[str] = set()
    for instruction in instructions:
        text = prompt_text(instruction, style)
        for special in SPECIAL_TOKENS:
            text = text.replace(special, " ")
        words.update(piece for piece, _ in splitter.pre_tokenize_str(text))
    vocab = {UNKNOWN_WORD: 0, **{word: i for i, word in enumerate(sorted(words), start=1)}}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token=UNKNOWN_WORD))
    tok.pre_tokenizer = splitter
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS])
    return tok


def tokenizer_from_json(text: str) -> Tokenizer:
    """A tokenizer from the contents of a `tokenizer.json` (as stored in the checkpoint metadata)."""
    try:
        return Tokenizer.from_str(text)
    except Exception as e:  # tokenizers raises a bare Exception on malformed input
        raise ValueError(f"not a valid tokenizer.json: {e}") from None


def prompt_text(instruction: str, style: str = "prismatic") -> str:
    """The prompt of ``style`` (:data:`PROMPT_TEMPLATES`: Prismatic's Qwen chat prompt by default); the
    instruction is lower-cased."""
    try:
        template = PROMPT_TEMPLATES[style]
    except KeyError:
        raise ValueError(f"unknown prompt style {style!r}; known: {sorted(PROMPT_TEMPLATES)}") from None
    return template.format(instruction=instruction.lower())


def prompt_ids(tok: Tokenizer, instruction: str, style: str = "prismatic") -> list[int]:
    """Token ids of the prompt: no BOS, so the first id is `<|im_start|>`."""
    ids = tok.encode(prompt_text(instruction, style), add_special_tokens=True).ids
    start = tok.token_to_id(IM_START)
    if start is None or not ids or ids[0] != start:
        raise ValueError(
            f"tokenizer does not start the prompt with {IM_START}: it lacks the Qwen special tokens or adds a BOS token"
        )
    return ids


def pad_prompts(
    prompts: list[list[int]], pad_id: int, length: int | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Right-pad token id lists to the longest (or to ``length``) -> ids (B, T) and the attention mask (B, T).
    Without ``length`` the mask is None when all have one length (None keeps SDPA on its unmasked causal path);
    with it there is always a mask, so a compiled forward sees one signature whatever the prompts."""
    longest = max(len(p) for p in prompts)
    if length is not None and length < longest:
        raise ValueError(f"pad_prompts: a prompt of {longest} tokens does not fit length {length}")
    width = longest if length is None else length
    ids = torch.full((len(prompts), width), pad_id, dtype=torch.long)
    mask = torch.zeros((len(prompts), width), dtype=torch.long)
    for row, p in enumerate(prompts):
        ids[row, : len(p)] = torch.tensor(p)
        mask[row, : len(p)] = 1
    return ids, (mask if length is not None or any(len(p) != longest for p in prompts) else None)
