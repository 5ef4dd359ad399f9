"""Session 14: name the shipped comparator in another weight file's manifest (pfs_cli.weights.save_comparator).

The comparator replaces the match trunk's blocks from its ``first_block`` (12) on and reads the network's own
blocks 0-11. A network trained with those blocks frozen (run 16: ``freeze`` up to ``match_encoder.net._blocks.11.``,
``bn_eval`` on the match encoder) gives it the same input, so the comparator still applies.

  cmp_attach.py WEIGHTS.pt [FROM=pfs-mv-default]
"""
import sys

import torch

from pfs_cli.weights import COMPARATOR_KEY, load_weights, read_state_dict, resolve_weights, save_comparator

target = sys.argv[1]
source_name = sys.argv[2] if len(sys.argv) > 2 else "pfs-mv-default"
source = load_weights(source_name)
new = read_state_dict(target)
old = source.model.state_dict()
prefix = "match_encoder.net."
shared = [k for k in old if k.startswith(prefix) and (k.startswith(prefix + "_conv_stem") or k.startswith(prefix + "_bn0")
          or any(k.startswith(f"{prefix}_blocks.{b}.") for b in range(source.comparator.first_block)))]
diff = [k for k in shared if not torch.equal(new[k].float(), old[k].float())]
assert shared and not diff, f"{len(diff)} of the comparator's {len(shared)} shared tensors differ: {diff[:3]}"
entry = source.manifest[COMPARATOR_KEY]
prov = dict(entry["provenance"], attached_from={"weights": str(resolve_weights(source_name)),
                                                 "sha256": source.manifest["sha256"],
                                                 "shared_tensors_equal": len(shared)})
print(save_comparator(source.comparator, target, prov, entry.get("metrics")))
