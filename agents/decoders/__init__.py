"""The four action decoders pi behind `ActionDecoder`: rnn, transformer, bev, llm."""

from .base import ActionDecoder, DecoderError
from .bev import BevDecoder
from .llm import LLMDecoder
from .rnn import RNNDecoder
from .transformer import TransformerDecoder

__all__ = ["ActionDecoder", "BevDecoder", "DecoderError", "LLMDecoder", "RNNDecoder", "TransformerDecoder"]
