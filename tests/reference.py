"""The float64 references under their old import name.

Kept so that test modules importing ``reference`` keep working; the helpers live in
:mod:`jaxcast.testing` (shared with the benchmarks), and new code imports them there.
"""

from jaxcast.testing import (all_hits_reference, brute_force, hit_distances,  # noqa: F401
                             inside_points, load_trimesh, random_box_rays, random_rays,
                             random_soup, triangle_box_overlap, closest_point,
                             closest_point_triangles, winding_number)
