"""rmjax: RoboMonitor in JAX / Flax. Importing it sets the process's malloc (``rmjax.host_memory``)."""

from rmjax import host_memory

host_memory.configure()
