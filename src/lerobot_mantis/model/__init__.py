"""The network's parts: the Qwen2.5-VL backbone with its meta queries, the DVF head (connector + Sana over DC-AE
latents) and the DiT action head. They depend on torch, transformers and diffusers, and on nothing else of the
package but the conversation format the backbone tokenises (`lerobot_mantis.language`)."""
