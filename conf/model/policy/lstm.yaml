# Recurrent action policy: LSTM over [memory features, embeddings, previous action].
rnn: lstm
hidden_dim: 256
num_layers: 1
action_embed_dim: 32
aux_from: observation       # what the aux heads read: observation ([x_t, x_g], the paper) | context (the memory contexts too, the reference) | recurrent
direction_bins: 0           # goal-relative heads: direction to the goal / to the path 1 m ahead in this many bins, and distance; 0 = off
feed_aux: false             # the heads' estimates are an input of the policy (the reference feeds its goal sensor)
