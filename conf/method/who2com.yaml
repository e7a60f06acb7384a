# Who2com (Liu et al., ICRA 2020): query/key handshake; soft attention over supporters while
# training, exactly one supporter (argmax) at evaluation; the ego's key is not scored.
defaults:
  - who2com_schema
  - /shared/method_head@_here_
  - _self_

name: who2com
query_dim: 8             # reference: 8 (kept; the ego's query is sent, not received)
key_dim: 64              # reference: 1024 for a 256x16x16 map; scaled to D = 64 (docs/methods.md)
handshake_hidden: 64     # hidden width of the query and key generators
fusion_dim: 128          # width E of the per-agent embedding; the head sees [e_0, support] = 2E
