"""vlnav encoder: VLM backends (SigLIP, CLIP, ViLT), dynamic batching, the encoder service.

In-process API: ``load_encoder(model, device="cpu", dtype=None, kind="joint") -> Encoder`` with
``.encode(images, texts) -> np.float32 [N, dim]``, ``.dim``, ``.model_id``, ``.is_tiny``, ``.family``; and
``ModelUnavailableError`` when weights are not available locally. Importing this package loads no torch.
"""

from vlnav.services.encoder.backends import Encoder, load_encoder
from vlnav.services.encoder.sources import ModelUnavailableError

__all__ = ["Encoder", "ModelUnavailableError", "load_encoder"]
