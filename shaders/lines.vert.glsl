#version 330 core
// Skeleton bones and joints: world positions, expanded to screen-space quads by lines.geom.
uniform mat4 u_view_proj;
in vec3 in_position;
void main() {
    gl_Position = u_view_proj * vec4(in_position, 1.0);
}
