# Recurrent action policy: GRU over [memory features, embeddings, previous action].
rnn: gru
hidden_dim: 256
num_layers: 1
action_embed_dim: 32
