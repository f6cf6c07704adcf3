"""Train Caicedo & Lazebnik's image-domain agent: pixel rectangles, nine actions.

    python recipes/caicedo.py            # on the distorted images (the paper's "SotA")
    python recipes/caicedo.py --unwarp   # on unwarped panoramas ("SotAU")

The same loop and options as ``multitask_ddqn.py``, with a DQN-only network.
"""

from multitask_ddqn import main

if __name__ == "__main__":
    main(network="dqn", env_kind="image", recipe="caicedo")
