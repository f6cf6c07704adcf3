"""Train the DQN-only agent (the paper's "DQN": no classification branch) and evaluate it.

    python recipes/ddqn.py [--preset quick] [--data synth-921] [--seed 0] ...

The same loop and options as ``multitask_ddqn.py``; only the network differs, and with no
classifier every one of the six test starts is run.
"""

from multitask_ddqn import main

if __name__ == "__main__":
    main(network="dqn", recipe="ddqn")
