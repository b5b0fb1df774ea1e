"""The policy service's Zenoh adapter (visuomotor diffusion policy server).

It announces liveliness and answers status queries; its keys are listed in proto/KEYS.md.
"""

from aba.service import Service


class PolicyService(Service):
    name = "policy"
