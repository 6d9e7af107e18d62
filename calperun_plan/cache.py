"""The bounded cache the optimisers keep compiled programs and swept corridors in.

It is :class:`perception.cache.BoundedCache` (the lower layer's, which the box queries use
too), named here where the planners import it.
"""

from perception.cache import BoundedCache

__all__ = ["BoundedCache"]
