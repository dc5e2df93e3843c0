"""`make bench`: every benchmark in turn; each prints a table and writes bench/results/*.json."""

from psi0_jax.bench import system1

if __name__ == "__main__":
    system1.main()
