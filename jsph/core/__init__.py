"""The bottom layer: configuration (the key schema `keys`), the error bits (`errors`), the kernel,
neighbour lists and particle sets. No physics state; imports nothing else of jsph."""
