#version 330 core
// The ground: a square at the subject's feet, faded out towards its edge.
uniform mat4 u_view_proj;
uniform vec2 u_center;
uniform float u_half;
uniform float u_ground;
in vec2 in_corner;  // -1..1
out vec2 v_uv;
out vec2 v_local;
out vec3 v_world;
void main() {
    vec3 p = vec3(u_center.x + in_corner.x * u_half, u_ground, u_center.y + in_corner.y * u_half);
    v_uv = in_corner * 0.5 + 0.5;
    v_local = in_corner;
    v_world = p;
    gl_Position = u_view_proj * vec4(p, 1.0);
}
