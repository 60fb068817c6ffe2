# Recurrent action policy: LSTM over [memory features, embeddings, previous action].
rnn: lstm
hidden_dim: 256
num_layers: 1
action_embed_dim: 32
