# When2com (Liu et al., CVPR 2020): handshake with the ego's own key in the attention; soft while
# training, links with weight > threshold at evaluation (no renormalisation, the ego included).
defaults:
  - when2com_schema
  - /shared/method_head@_here_
  - _self_

name: when2com
query_dim: 8             # reference (mrms_when2com): 32; scaled with the key (docs/methods.md)
key_dim: 64              # reference: 1024; scaled to D = 64
handshake_hidden: 64     # hidden width of the query and key generators
threshold: 0.2           # activated mode of the reference code
ego_bias: 0.0            # coperception adds 0.001 to the ego's (diagonal) weight; 0 = off
fusion_dim: 128          # width E of the per-agent embedding (= the head's input)
