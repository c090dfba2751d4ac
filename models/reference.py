"""The reference strategy: SimLingo/BLUE's own code path, behind the same interface as the fused policy.

It decides exactly what `Policy` decides (a test proves it) and exists to measure what the fused path saves:
- the gate's input comes from a prompt-only pass (no action queries appended);
- language is generated without a KV cache, the whole [prompt ; text] sequence recomputed for every token;
- in direct mode the vision tower runs again and [prompt ; queries] is encoded a second time for the action.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from bluevla.models.decoders import Generation, generate_reference
from bluevla.models.policy import Policy, PromptInputs
from bluevla.models.prefill import Prefill, queries_after, reference_prefill
from bluevla.models.types import OnToken


class ReferencePolicy(Policy):
    strategy = "reference"

    def _prefill(self, embeds: torch.Tensor, *, queries: bool, query_embeds: torch.Tensor | None = None) -> Prefill:
        return reference_prefill(self.model, embeds, query_embeds)  # no queries run: the action needs its own pass

    def _generate(self, prefill: Prefill, *, on_token: OnToken | None,
                  cancelled: Callable[[], bool] | None) -> Generation:
        return generate_reference(self.model, prefill, max_new_tokens=self.max_new_tokens, on_token=on_token,
                                  cancelled=cancelled)

    def _direct_queries(self, prefill: Prefill, inputs: PromptInputs) -> torch.Tensor:
        again = self._embed(inputs)  # the image through the vision tower a second time
        return queries_after(self.model, again, None, prefill.queries)  # (30, d)
