"""Navigation policies of C-Nav: frozen backbones, the multimodal encoder f, four action decoders pi
(rnn, transformer, bev, llm) behind `NavPolicy`, behaviour cloning and checkpoints. See README.md (Agents)."""
