# CNN: VehicleConvExtractor (Conv1d 32 k3 s3, Conv1d 32 k1, max-pool) + ego → 64 → n_actions
# (about 3.9k parameters for Agent2).
name: cnn
hidden: [64]
n_filters: [32, 32]
conv_impl: linear
